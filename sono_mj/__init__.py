"""sono-mj: robotic ultrasound probe navigation in MuJoCo.

Importing the package registers the gymnasium environment ``SonoMJ/ProbeNav-v0``.
"""

from sono_mj.pose import ProbePose, orientation_error, pose_errors, position_error
from sono_mj.volume import Volume, load_volume, save_volume
from sono_mj.surface import SurfaceMap, extract_surface
from sono_mj.imaging import ConvexProbe, LinearProbe, make_probe, sample_image, sample_plane

__version__ = "0.1.0"

__all__ = [
    "ConvexProbe",
    "LinearProbe",
    "ProbePose",
    "SurfaceMap",
    "Volume",
    "extract_surface",
    "load_volume",
    "make_probe",
    "orientation_error",
    "pose_errors",
    "position_error",
    "sample_image",
    "sample_plane",
    "save_volume",
]


def _register() -> None:
    import gymnasium

    if "SonoMJ/ProbeNav-v0" not in gymnasium.registry:
        gymnasium.register(id="SonoMJ/ProbeNav-v0", entry_point="sono_mj.env:ProbeNavEnv")


_register()

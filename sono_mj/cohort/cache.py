"""On-disk cache of the cohort: build once, reuse while its key matches.

Location: ``cache_dir`` argument, else the ``SONO_MJ_CACHE`` environment variable, else
``platformdirs.user_cache_dir("sono-mj")`` (e.g. ``~/.cache/sono-mj`` on Linux). Each cohort
lives in its own folder named after its key (generator version, seed, voxel size, goal
level and side) and holds one ``.npz`` per volume with its ``.goal.json`` sidecar (written
by :func:`sono_mj.save_volume`) and a ``manifest.json``. A cohort is valid when the
manifest's key matches and every file it lists exists with the recorded size; files that
are missing or damaged are regenerated, the rest reused. A changed key is a new folder.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from sono_mj.cohort import generator
from sono_mj.cohort.splits import MAX_SCANS, N_SUBJECTS, cohort_ids, split_ids
from sono_mj.exceptions import ConfigurationError, VolumeError
from sono_mj.volume import Volume, goal_path, load_volume, save_volume

ENV_VAR = "SONO_MJ_CACHE"
MANIFEST = "manifest.json"


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    """The cache root: argument, else ``$SONO_MJ_CACHE``, else the user cache dir."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("sono-mj"))


def cohort_key(seed: int = 0, voxel_mm: float = 0.5) -> dict:
    """What identifies a cohort build (any change means a rebuild)."""
    if int(seed) != seed:
        raise ConfigurationError(f"cohort seed must be an integer, got {seed!r}")
    generator._check_args(0, 0, voxel_mm)
    return {
        "generator_version": generator.GENERATOR_VERSION,
        "seed": int(seed),
        "voxel_mm": round(float(voxel_mm), 6),
        "level": generator.GOAL_LEVEL,
        "side": generator.GOAL_SIDE,
        "volumes": len(cohort_ids(seed)),
    }


def _key_hash(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]


def cohort_dir(seed: int = 0, voxel_mm: float = 0.5, cache_dir: str | os.PathLike | None = None) -> Path:
    """The folder of the cohort with this key (it need not exist yet)."""
    key = cohort_key(seed, voxel_mm)
    vox = f"{key['voxel_mm']:g}".replace(".", "p")
    return cache_root(cache_dir) / f"cohort-v{key['generator_version']}-seed{key['seed']}-{vox}mm-{_key_hash(key)}"


def _file_name(subject: int, scan: int) -> str:
    return f"sub{subject:02d}_scan{scan}.npz"


def _read_manifest(folder: Path, key: dict) -> dict:
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    if not isinstance(manifest, dict) or manifest.get("key") != key or not isinstance(manifest.get("files"), dict):
        return {}
    return manifest


def _file_ok(folder: Path, name: str, entry: dict) -> bool:
    path = folder / name
    try:
        return path.stat().st_size == entry.get("size") and goal_path(path).stat().st_size == entry.get("sidecar_size")
    except OSError:
        return False


def _write_json_atomic(path: Path, content: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(content, indent=2))
    os.replace(tmp, path)


def is_valid(seed: int = 0, voxel_mm: float = 0.5, cache_dir: str | os.PathLike | None = None) -> bool:
    """Whether the cached cohort of this key is complete and intact."""
    folder = cohort_dir(seed, voxel_mm, cache_dir)
    key = cohort_key(seed, voxel_mm)
    manifest = _read_manifest(folder, key)
    files = manifest.get("files", {})
    names = [_file_name(s, k) for s, k in cohort_ids(seed)]
    return bool(manifest.get("complete")) and all(n in files and _file_ok(folder, n, files[n]) for n in names)


def _build_one(folder: Path, subject: int, scan: int, seed: int, voxel_mm: float) -> tuple[str, dict]:
    """Generate and write one volume atomically; returns its manifest entry."""
    name = _file_name(subject, scan)
    volume = generator.generate_volume(subject, scan, seed=seed, voxel_mm=voxel_mm)
    tmp = folder / f".{name[:-4]}.{os.getpid()}.tmp.npz"
    save_volume(volume, tmp, extra=volume.metadata)
    os.replace(goal_path(tmp), goal_path(folder / name))
    os.replace(tmp, folder / name)
    return name, {
        "subject": subject,
        "scan": scan,
        "size": (folder / name).stat().st_size,
        "sidecar_size": goal_path(folder / name).stat().st_size,
        "shape": list(volume.shape),
    }


def build_cohort(
    seed: int = 0,
    voxel_mm: float = 0.5,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    workers: int = 1,
) -> Path:
    """Generate the cohort of ``seed`` at ``voxel_mm`` into the cache; returns its folder.

    Reuses every volume already there and intact under the same key; writes the manifest
    after each volume, so an interrupted build resumes where it stopped. ``workers`` > 1
    generates in that many processes (0: one per CPU); the result is the same.
    """
    key = cohort_key(seed, voxel_mm)
    if int(workers) != workers or workers < 0:
        raise ConfigurationError(f"workers must be a non-negative integer, got {workers!r}")
    folder = cohort_dir(seed, voxel_mm, cache_dir)
    manifest = _read_manifest(folder, key)
    files: dict = dict(manifest.get("files", {}))
    ids = cohort_ids(seed)
    todo = [(s, k) for s, k in ids if not (_file_name(s, k) in files and _file_ok(folder, _file_name(s, k), files[_file_name(s, k)]))]
    if not todo and manifest.get("complete"):
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"sono-mj cohort ({key['voxel_mm']:g} mm)", unit="vol")

    def record(name: str, entry: dict) -> None:
        files[name] = entry
        _write_json_atomic(folder / MANIFEST, {"key": key, "complete": False, "files": files})
        if bar is not None:
            bar.update(1)

    n_workers = (os.cpu_count() or 1) if workers == 0 else int(workers)
    try:
        if n_workers <= 1 or len(todo) <= 1:
            for subject, scan in todo:
                record(*_build_one(folder, subject, scan, seed, voxel_mm))
        else:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=min(n_workers, len(todo))) as pool:
                futures = [pool.submit(_build_one, folder, s, k, seed, voxel_mm) for s, k in todo]
                for future in as_completed(futures):
                    record(*future.result())
    finally:
        if bar is not None:
            bar.close()
    _write_json_atomic(folder / MANIFEST, {"key": key, "complete": True, "files": files})
    return folder


def prune(cache_dir: str | os.PathLike | None = None, dry_run: bool = False) -> list[Path]:
    """Remove cohort folders of other generator versions from the cache root; returns them.

    Folders of the current version (any seed or voxel size) are kept. Nothing else in the
    cache root is touched.
    """
    import shutil

    removed = []
    root = cache_root(cache_dir)
    if not root.is_dir():
        return removed
    for folder in sorted(root.glob("cohort-v*")):
        if not folder.is_dir():
            continue
        try:
            version = json.loads((folder / MANIFEST).read_text())["key"]["generator_version"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError):
            version = folder.name.split("-")[1][1:]  # cohort-v<version>-...
        if version != generator.GENERATOR_VERSION:
            removed.append(folder)
            if not dry_run:
                shutil.rmtree(folder, ignore_errors=True)
    return removed


def load_split(
    setting: str = "intra",
    part: str = "train",
    seed: int = 0,
    voxel_mm: float = 0.5,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> list[Volume]:
    """The volumes (with goals and metadata) of ``part`` of ``setting``; builds the cache if needed."""
    ids = split_ids(setting, part, seed)
    folder = build_cohort(seed=seed, voxel_mm=voxel_mm, cache_dir=cache_dir, progress=progress)
    volumes = []
    for subject, scan in ids:
        path = folder / _file_name(subject, scan)
        try:
            volumes.append(load_volume(path))
        except VolumeError:
            # damaged since the check: regenerate this one and retry once
            (folder / MANIFEST).unlink(missing_ok=True)
            folder = build_cohort(seed=seed, voxel_mm=voxel_mm, cache_dir=cache_dir, progress=progress)
            volumes.append(load_volume(path))
    return volumes


def _load_extra(ids: list[tuple[int, int]], seed: int, voxel_mm: float, cache_dir: str | os.PathLike | None,
                progress: bool, desc: str) -> list[Volume]:
    """Volumes ``(subject, scan)`` outside the cohort, generated on first use into ``extra/``."""
    folder = cohort_dir(seed, voxel_mm, cache_dir) / "extra"
    folder.mkdir(parents=True, exist_ok=True)
    todo = [(s, k) for s, k in ids if not (folder / _file_name(s, k)).exists()]
    if todo:
        from tqdm import tqdm

        for subject, scan in tqdm(todo, desc=f"{desc} ({voxel_mm:g} mm)", unit="vol", disable=not progress):
            _build_one(folder, subject, scan, seed, voxel_mm)
    return [load_volume(folder / _file_name(s, k)) for s, k in ids]


def _check_count(what: str, count: int) -> None:
    if int(count) != count or count < 0:
        raise ConfigurationError(f"{what} must be a non-negative integer, got {count!r}")


def load_extra_patients(
    count: int,
    seed: int = 0,
    voxel_mm: float = 0.5,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> list[Volume]:
    """``count`` fresh virtual patients beyond the cohort's 17 subjects (one scan each of
    subjects 17, 18, ...), generated on first use into the cohort's cache folder.

    Their subject parameters are drawn from ``(seed, subject)`` like the cohort's, so no
    extra patient shares a test subject's anatomy; they are training data only.
    """
    _check_count("extra patients", count)
    ids = [(N_SUBJECTS + i, 0) for i in range(int(count))]
    return _load_extra(ids, seed, voxel_mm, cache_dir, progress, "extra patients")


def extra_scan_ids(setting: str, per_subject: int, seed: int = 0) -> list[tuple[int, int]]:
    """``(subject, scan)`` of ``per_subject`` further scans of every subject of ``setting``'s
    training part: scan numbers from :data:`~sono_mj.cohort.splits.MAX_SCANS` on, which no
    cohort volume uses, so none of them is a test volume. In the inter-patient setting the
    test subjects get none (their anatomy stays unseen); in the intra-patient setting every
    subject has training scans, as in the paper, and gets new ones."""
    _check_count("extra scans per subject", per_subject)
    subjects = sorted({s for s, _ in split_ids(setting, "train", seed)})
    return [(s, MAX_SCANS + k) for s in subjects for k in range(int(per_subject))]


def load_extra_scans(
    setting: str,
    per_subject: int,
    seed: int = 0,
    voxel_mm: float = 0.5,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> list[Volume]:
    """Further scans of the training subjects (:func:`extra_scan_ids`): the same anatomy
    under another set-up (volume extent, patient shift and yaw, gain, dynamic range, shadows,
    speckle), generated on first use into the cohort's cache folder. Training data only."""
    return _load_extra(extra_scan_ids(setting, per_subject, seed), seed, voxel_mm, cache_dir, progress, "extra scans")

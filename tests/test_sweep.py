"""train.sweep without Ray: specs, trial expansion, trainer arguments, the seed statistics.
(The sweep on a local Ray cluster is in tests/test_distributed.py, sharing one Ray start.)"""

from __future__ import annotations

from pathlib import Path

import pytest

from sono_mj.exceptions import ConfigurationError
from train.dqn import build_parser, resolve_config
from train.sweep import expand_trials, flags_to_argv, load_spec, seed_statistics, trainer_argv

REPO = Path(__file__).resolve().parents[1]


def _spec(tmp_path: Path, text: str, suffix: str = ".toml") -> Path:
    path = tmp_path / f"spec{suffix}"
    path.write_text(text)
    return path


def test_committed_specs_expand_to_their_grids() -> None:
    table1 = load_spec(REPO / "train" / "sweeps" / "table1.toml")
    trials = expand_trials(table1)
    assert len(trials) == 2 * 2 * 3
    assert {t.group() for t in trials} == {(("setting", s), ("conf", c)) for s in ("intra", "inter") for c in (False, True)}
    ablation = expand_trials(load_spec(REPO / "train" / "sweeps" / "ablation_double_nstep.toml"))
    assert len(ablation) == 12 and len({t.name for t in ablation}) == 12


def test_trial_arguments_reach_the_trainer_config(tmp_path: Path) -> None:
    spec = load_spec(_spec(tmp_path, """
name = "t"
[trainer]
preset = "smoke"
lr_values = [0.01, 0.001, 0.0005, 0.0001]
[grid]
conf = [false, true]
seed = [3]
[resources]
cpu = 2
"""), out=tmp_path / "out")
    trials = expand_trials(spec)
    assert [t.name for t in trials] == ["conf-false_seed-3", "conf-true_seed-3"]
    cfg = resolve_config(vars(build_parser().parse_args(trainer_argv(spec, trials[1], tmp_path / "r"))))
    assert (cfg.conf, cfg.seed, cfg.preset, cfg.threads, cfg.test_eval, cfg.progress) == (True, 3, "smoke", 2, False, False)
    assert cfg.lr_values == (0.01, 0.001, 0.0005, 0.0001) and cfg.run_dir == str(tmp_path / "r")
    assert flags_to_argv({"double": False, "image_shape": [32, 32]}) == ["--no-double", "--image-shape", "32", "32"]


@pytest.mark.parametrize("text, message", [
    ("[grid]\nlearning_rate = [1]\n", "grid.learning_rate is not an option"),
    ("[trainer]\nrun_dir = 'x'\n", "trainer.run_dir: the sweep sets it"),
    ("[grid]\nseed = []\n", "grid.seed must be a non-empty list"),
    ("[resources]\ncpus = 1\n", "unknown key resources.cpus"),
    ("[trainer]\nrobot = 'ur5'\n", "rejects"),
    ("[grid\n", "not valid TOML"),
])
def test_bad_specs_name_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = _spec(tmp_path, text)
    with pytest.raises(ConfigurationError, match=message) as err:
        load_spec(path)
    assert str(path) in str(err.value)


def test_yaml_specs_read_like_toml(tmp_path: Path) -> None:
    pytest.importorskip("yaml")
    spec = load_spec(_spec(tmp_path, "name: y\ntrainer: {preset: smoke}\ngrid: {seed: [0, 1]}\n", ".yaml"))
    assert [t.flags for t in expand_trials(spec)] == [{"preset": "smoke", "seed": 0}, {"preset": "smoke", "seed": 1}]


def test_seed_statistics_are_mean_and_sample_std() -> None:
    mean, std = seed_statistics([0.25, 0.5, 0.0])
    assert mean == pytest.approx(0.25)
    assert std == pytest.approx(0.25)  # sqrt(((0)^2 + 0.25^2 + 0.25^2) / 2)
    assert seed_statistics([0.4])[0] == 0.4 and seed_statistics([0.4])[1] != seed_statistics([0.4])[1]  # NaN

"""train.dqn's phase 0 (``--imitation``, the quick preset): train.supervised's DAgger
imitator starts the Q-network. The run must be exactly the two-command composition it
stands for (``train.supervised`` then ``train.dqn --init-network``), a run killed inside
the imitation must resume to the uninterrupted result, and clashing options are refused
before any work."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import train.supervised as sup
from train.dqn import IMITATION_DIR, PRESETS, build_parser, env_kwargs, imitation_argv, main, resolve_config


@pytest.fixture(scope="module")
def phantom_file(tmp_path_factory) -> str:
    from sono_mj.phantom import phantom_volumes
    from sono_mj.volume import save_volume

    return str(save_volume(phantom_volumes(1, voxel_mm=2.0)[0], tmp_path_factory.mktemp("phantom") / "phantom.npz"))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _flags(volume: str, run: Path) -> list[str]:
    """The smoke preset with a tiny imitation phase on the phantom (no test split)."""
    return ["--preset", "smoke", "--volumes", volume, "--run-dir", str(run), "--no-progress", "--eval-episodes", "1",
            "--max-steps", "10", "--threads", "1", "--imitation", "--imitation-states", "40", "--imitation-epochs", "1",
            "--imitation-rounds", "1", "--imitation-round-states", "16", "--imitation-round-epochs", "1",
            "--imitation-extra-patients", "0", "--turn-round-deg", "45"]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["state_dict"]


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_imitation_argv_carries_the_runs_images_network_and_expert(tmp_path: Path) -> None:
    cfg = resolve_config({"preset": "quick", "seed": 3, "setting": "inter"})
    args = sup.build_parser().parse_args(imitation_argv(cfg, tmp_path / "imitation"))
    assert (args.setting, args.seed, args.frame_stack, args.action_code, args.turn_round_deg) == ("inter", 3, 16, True, 45.0)
    assert (tuple(args.image_shape), args.width, args.voxel_mm, args.robot) == ((64, 64), 0.5, 1.0, "none")
    assert (args.states, args.dagger_rounds, args.dagger_states, args.epochs, args.dagger_epochs) == (24_000, 3, 12_000, 4, 2)
    assert args.augment and args.augment_compression_mm == 5.0 and args.extra_patients == 60
    assert not args.closed_loop and args.volumes is None and args.out == str(tmp_path / "imitation")
    assert PRESETS["quick"]["imitation"] and not resolve_config({"preset": "smoke"}).imitation


def test_imitation_run_is_the_composition_and_resumes_from_inside_the_imitation(tmp_path: Path, phantom_file: str, monkeypatch) -> None:
    whole = tmp_path / "whole"
    assert main(_flags(phantom_file, whole)) == 0
    imitator = _weights(whole / IMITATION_DIR / "q_network.pt")
    final = _weights(whole / "q_network.pt")
    assert not _same(imitator, final)  # RL went on from it
    summary = json.loads((whole / "summary.json").read_text())
    assert summary["imitation"]["training_states"] == 56 and summary["imitation"]["test_accuracy"] is None  # --volumes: no test split

    # the same by hand: train.supervised, then train.dqn --init-network on its network
    by_hand = tmp_path / "by-hand"
    cfg = resolve_config(vars(build_parser().parse_args(_flags(phantom_file, whole))))  # the same flags as the run
    assert sup.main(imitation_argv(cfg, by_hand / "imitator")) == 0
    assert _same(imitator, _weights(by_hand / "imitator" / "q_network.pt"))
    flags = _flags(phantom_file, by_hand / "rl")
    flags = flags[: flags.index("--imitation")] + ["--turn-round-deg", "45", "--init-network", str(by_hand / "imitator")]
    assert main(flags) == 0
    assert _same(final, _weights(by_hand / "rl" / "q_network.pt"))

    # killed while collecting the DAgger round: the first round is checkpointed, --resume finishes it
    killed = tmp_path / "killed"

    class Killed(Exception):
        pass

    real_collect = sup.collect_states

    def collect_until_round_1(env, num_states, behaviour, expert_prob, seed, progress=True, desc="states"):
        if desc == "DAgger round 1":
            raise Killed
        return real_collect(env, num_states, behaviour, expert_prob, seed, progress, desc)

    monkeypatch.setattr(sup, "collect_states", collect_until_round_1)
    with pytest.raises(Killed):
        main(_flags(phantom_file, killed))
    monkeypatch.setattr(sup, "collect_states", real_collect)
    assert (killed / IMITATION_DIR / sup.CHECKPOINT).is_file() and not (killed / IMITATION_DIR / "q_network.pt").exists()
    assert main(["--resume", "--run-dir", str(killed)]) == 0
    report = json.loads((killed / IMITATION_DIR / "supervised.json").read_text())
    assert report["resumed_after_rounds"] == [0]
    assert _same(final, _weights(killed / "q_network.pt"))


@pytest.mark.parametrize("clash, named", [(["--init-network", "agents/x"], "--init-network"), (["--dueling"], "--dueling"),
                                          (["--probe", "convex"], "--probe convex"),
                                          (["--imitation-extra-patients", "5"], "--volumes with --imitation-extra-patients")])
def test_clashing_options_are_refused_before_any_work(tmp_path: Path, phantom_file: str, clash: list[str], named: str) -> None:
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match=named):
        main([*_flags(phantom_file, run), *clash])
    assert not (run / IMITATION_DIR).exists()


@pytest.mark.parametrize(("name", "factor"), [("hour", 5), ("long", 10)])
def test_hour_and_long_presets_are_the_quick_preset_with_a_longer_rl_phase(name: str, factor: int) -> None:
    """The runs docs/training.md measured: the quick preset's imitation and DQfD start, then
    5x (hour) or 10x (long) its training steps with the schedules stretched alike."""
    quick, longer = (resolve_config({"preset": p}) for p in ("quick", name))
    differ = {f: (getattr(quick, f), getattr(longer, f)) for f in vars(quick) if getattr(quick, f) != getattr(longer, f)}
    assert differ == {"preset": ("quick", name), "iterations": (2_000, 2_000 * factor),
                      "eps_decay_steps": (10_000, 10_000 * factor),
                      "lr_boundaries": ((700, 1_400, 1_800), tuple(b * factor for b in (700, 1_400, 1_800)))}
    assert longer.imitation and longer.expert_labels and longer.lr_values == (1e-4, 1e-4, 5e-5, 2.5e-5)


def test_fast_preset_is_the_hour_preset_with_phase_0s_fresh_patients_and_press_in_rl() -> None:
    """The recipe docs/training.md measured on both splits: the hour preset, the 60 fresh
    generated patients phase 0 trains on also in the RL phase's environments, and phase 0's
    press (U(0, 5) mm) alone in the learner's sampled states."""
    from train.dqn import learner_augmentation

    hour, fast = (resolve_config({"preset": p}) for p in ("hour", "fast"))
    differ = {f: (getattr(hour, f), getattr(fast, f)) for f in vars(hour) if getattr(hour, f) != getattr(fast, f)}
    assert differ == {"preset": ("hour", "fast"), "extra_patients": (0, 60), "augment_compression_mm": (0.0, 5.0)}
    assert fast.imitation_extra_patients == 60 and fast.imitation_compression_mm == fast.augment_compression_mm
    assert env_kwargs(fast, "train")["extra_patients"] == 60 and "extra_patients" not in env_kwargs(hour, "train")
    press = learner_augmentation(fast)
    assert (press.compression_mm, press.gain, press.speckle, press.shift) == (5.0, 1.0, 0.0, 0) and learner_augmentation(hour) is None

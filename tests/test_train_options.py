"""The sample-efficiency options of train.dqn, each against a hand-computed reference:
n-step returns, Double DQN targets, dueling heads, the output batch norm, expert labels
on agent transitions, augmentation, fresh virtual patients."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sono_mj.exceptions import ConfigurationError
import torch
from torch import nn

from train.augment import Augmentation
from train.dqn import Config, Rollout, dqn_update, make_vector_env, td_targets
from train.replay import ReplayMemory
from train.sononet import SonoNet16
from tests.toy import ENV_ID

K, H, W = 4, 3, 2
GAMMA = 0.9


def frame(v: int) -> np.ndarray:
    return np.full((H, W), v, np.uint8)


def fill_episode(mem: ReplayMemory, first: int, rewards: list[float], terminated_at_end: bool, expert: list[int] | None = None) -> None:
    """An episode whose frame values count up from ``first``; step t earns rewards[t]."""
    obs = np.stack([frame(first)] * K)
    mem.start_episode(0, obs)
    for t, r in enumerate(rewards):
        nxt = np.concatenate([obs[1:], frame(first + t + 1)[None]])
        mem.add(0, t % 10, r, terminated_at_end and t == len(rewards) - 1, nxt, -1 if expert is None else expert[t])
        obs = nxt


def all_transitions(mem: ReplayMemory, n_step: int) -> dict[int, tuple[float, float, float, int]]:
    """Sample until every transition was seen: first-frame value of obs -> (return, discount, terminated, newest next frame)."""
    seen: dict[int, tuple[float, float, float, int]] = {}
    for _ in range(50):
        b = mem.sample(64, n_step, GAMMA)
        for i in range(64):
            key = int(b.obs[i, -1, 0, 0])
            seen[key] = (float(b.rewards[i]), float(b.discounts[i]), float(b.terminated[i]), int(b.next_obs[i, -1, 0, 0]))
    return seen


def test_n_step_returns_equal_hand_computed_sums() -> None:
    mem = ReplayMemory(100, (H, W), K, seed=0)
    fill_episode(mem, 10, [1.0, 2.0, 3.0, 4.0, 5.0], terminated_at_end=True)     # frames 10..15, ends terminal
    fill_episode(mem, 40, [0.5, -1.0, 2.0], terminated_at_end=False)             # frames 40..43, truncated
    got = all_transitions(mem, n_step=3)
    g = GAMMA
    # from frame 10 (step 0): r0 + g r1 + g^2 r2, bootstrap from frame 13 with g^3
    assert got[10] == pytest.approx((1 + g * 2 + g * g * 3, g**3, 0.0, 13))
    assert got[12] == pytest.approx((3 + g * 4 + g * g * 5, g**3, 1.0, 15))       # reaches the terminal step
    assert got[13] == pytest.approx((4 + g * 5, g**2, 1.0, 15))                  # cut by termination
    assert got[14] == pytest.approx((5.0, g, 1.0, 15))
    assert got[41] == pytest.approx((-1.0 + g * 2.0, g**2, 0.0, 43))             # cut by the episode's end (truncation)
    one = all_transitions(mem, n_step=1)
    assert one[10] == pytest.approx((1.0, g, 0.0, 11))
    assert 15 not in got and 43 not in got                                       # last frames start no transition


def test_n_step_stops_at_the_newest_slot() -> None:
    mem = ReplayMemory(100, (H, W), K, seed=0)
    obs = np.stack([frame(1)] * K)
    mem.start_episode(0, obs)
    for t in range(2):  # an episode still running: two steps so far
        nxt = np.concatenate([obs[1:], frame(2 + t)[None]])
        mem.add(0, 0, 1.0, False, nxt)
        obs = nxt
    got = all_transitions(mem, n_step=5)
    assert got[1] == pytest.approx((1 + GAMMA, GAMMA**2, 0.0, 3))


class Fixed(nn.Module):
    """A 'network' returning fixed Q-values per sample (the states are indices)."""

    def __init__(self, q: torch.Tensor) -> None:
        super().__init__()
        self.q = q

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.q[x.view(len(x), -1)[:, 0].long()]


def test_double_dqn_target_uses_online_argmax_and_target_value() -> None:
    online = Fixed(torch.tensor([[1.0, 5.0, 0.0], [3.0, 0.0, 2.0]]))
    target = Fixed(torch.tensor([[7.0, 2.0, 9.0], [1.0, 4.0, 6.0]]))
    next_obs = torch.tensor([[0], [1]])
    r, term, disc = torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0]), torch.tensor([0.5, 0.5])
    double = td_targets(target, r, next_obs, term, disc, online)
    plain = td_targets(target, r, next_obs, term, disc)
    assert double.tolist() == pytest.approx([1 + 0.5 * 2.0, 1.0])   # online picks action 1, target values it 2
    assert plain.tolist() == pytest.approx([1 + 0.5 * 9.0, 1.0])    # max of the target


def test_dueling_head_is_value_plus_centred_advantage() -> None:
    torch.manual_seed(0)
    net = SonoNet16(4, 10, 0.25, dueling=True).eval()
    x = torch.randint(0, 255, (3, 4, 32, 32), dtype=torch.uint8)
    raw = net.adaptation(net.features(x.float() / 255)).mean(dim=(2, 3))  # (3, 11): V, A_0..A_9
    q = net(x)
    assert q.shape == (3, 10)
    assert torch.allclose(q.mean(dim=1), raw[:, 0], atol=1e-6)
    assert torch.allclose(q - q.mean(dim=1, keepdim=True), raw[:, 1:] - raw[:, 1:].mean(dim=1, keepdim=True), atol=1e-6)
    plain = SonoNet16(4, 10, 0.25)
    last = lambda m: [p for p in m.adaptation[3].parameters()][0]  # noqa: E731
    assert last(net).shape[0] == 11 and last(plain).shape[0] == 10


def test_without_head_norm_train_mode_q_values_are_not_standardised() -> None:
    torch.manual_seed(0)
    x = torch.randint(0, 255, (16, 4, 32, 32), dtype=torch.uint8)
    with_bn = SonoNet16(4, 10, 0.25).train()(x)
    assert torch.allclose(with_bn.mean(dim=0), torch.zeros(10), atol=1e-5)  # batch norm: zero batch mean per action
    net = SonoNet16(4, 10, 0.25, head_norm=False)
    assert not isinstance(net.adaptation[-1], nn.BatchNorm2d)
    assert net.config()["head_norm"] is False
    with torch.no_grad():
        net.adaptation[3].bias.fill_(3.0)
    q = net.train()(x)
    assert torch.allclose(q.mean(dim=0), torch.full((10,), 3.0), atol=2.0) and q.mean() > 1.0


def toy_cfg(**overrides) -> Config:
    base = Config(env_id=ENV_ID, image_shape=(16, 16), width=0.25, max_steps=20, buffer_size=500, batch_size=16,
                  pretrain_demos=0, pretrain_updates=0, demo_init=0, eval_episodes=0, progress=False, test_eval=False)
    return replace(base, **overrides)


def test_expert_labels_are_stored_with_agent_transitions_and_supervise_the_update() -> None:
    cfg = toy_cfg()
    envs = make_vector_env(cfg, "train", 1)
    replay = ReplayMemory(200, (16, 16), 4, 1, seed=0)
    rollout = Rollout(envs, seed=0, replay=replay)
    obs = rollout.reset()
    rng = np.random.default_rng(0)
    expected = []
    for _ in range(40):
        labels = np.asarray(envs.call("expert_action"), dtype=np.int64)
        actions = rng.integers(0, 10, size=1)  # the agent acts randomly, the expert labels its states
        expected.append((int(labels[0]), int(actions[0])))
        obs, _ = rollout.step(actions, labels)
    envs.close()
    stored = [(int(replay.expert_actions[0, j]), int(replay.actions[0, j])) for j in range(replay.slots) if replay.has_transition[0, j]]
    assert stored == expected
    assert any(e != a for e, a in expected)  # labels are the expert's, not the agent's actions
    net, target = SonoNet16(4, 10, 0.25), SonoNet16(4, 10, 0.25).eval()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    with_labels = dqn_update(net, target, opt, replay, cfg, torch.device("cpu"), 1e-3, margin_weight=1.0)
    assert "margin_loss" in with_labels and with_labels["loss"] > with_labels["td_loss"]
    replay.expert_actions[:] = -1  # no labels: the large-margin term has nothing to supervise
    without = dqn_update(net, target, opt, replay, cfg, torch.device("cpu"), 1e-3, margin_weight=1.0)
    assert "margin_loss" not in without and float(without["loss"]) == pytest.approx(float(without["td_loss"]))


@pytest.mark.parametrize("demo_epsilon", [0.0, 0.5])
def test_demo_epsilon_executes_random_actions_labelled_by_the_expert(tmp_path: Path, demo_epsilon: float) -> None:
    from sono_mj.phantom import phantom_volumes
    from sono_mj.volume import save_volume
    from train.checkpoint import latest_checkpoint, load_checkpoint
    from train.dqn import main

    volume = str(save_volume(phantom_volumes(1)[0], tmp_path / "phantom.npz"))
    run = tmp_path / "run"
    assert main(["--preset", "smoke", "--volumes", volume, "--run-dir", str(run), "--no-progress", "--threads", "1",
                 "--pretrain-demos", "300", "--demo-init", "300", "--pretrain-updates", "2", "--iterations", "1",
                 "--eval-episodes", "0", "--no-test-eval", "--demo-epsilon", str(demo_epsilon)]) == 0
    _, replay = load_checkpoint(latest_checkpoint(run))
    labelled = replay.has_transition & (replay.expert_actions >= 0)  # the demonstrations
    assert labelled.sum() >= 250
    off_label = float(np.mean(replay.actions[labelled] != replay.expert_actions[labelled]))
    if demo_epsilon == 0:
        assert off_label == 0.0  # the paper's demonstrations: the executed action is the label
    else:
        assert 0.3 < off_label < 0.6  # 0.5 x 9/10 of the steps execute another action than the label


def test_augmentation_keeps_shape_dtype_and_anatomy_and_changes_pixels() -> None:
    rng = np.random.default_rng(0)
    states = torch.zeros((8, 4, 24, 20), dtype=torch.uint8)
    states[:, :, 6:18, 5:15] = torch.randint(40, 200, (8, 4, 12, 10), dtype=torch.uint8)
    out = Augmentation()(states, rng)
    assert out.shape == states.shape and out.dtype == torch.uint8
    assert (out != states).float().mean() > 0.2
    # no shift: zero pixels stay zero and the bright region stays where it was
    still = Augmentation(shift=0)(states, np.random.default_rng(1))
    assert torch.all(still[states == 0] == 0)
    assert torch.all(still[:, :, 6:18, 5:15].float().mean(dim=(2, 3)) > 20)
    # the frames of one state get the same transform (motion between frames is kept)
    same = torch.zeros((2, 4, 24, 20), dtype=torch.uint8) + 100
    aug = Augmentation()(same, np.random.default_rng(2))
    assert torch.equal(aug[:, 0], aug[:, 3])
    again = Augmentation()(states, np.random.default_rng(0))
    assert torch.equal(again, out)  # reproducible from the generator
    with pytest.raises(ValueError, match="uint8"):
        Augmentation()(states.float(), rng)


def test_extra_patients_are_new_subjects_never_test_anatomy(tmp_path: Path) -> None:
    from sono_mj.cohort import load_extra_patients
    from sono_mj.cohort.anatomy import sample_subject
    from sono_mj.cohort.splits import N_SUBJECTS, split_ids

    extra = load_extra_patients(2, voxel_mm=2.0, cache_dir=tmp_path, progress=False)
    assert len(extra) == 2 and all(v.goal is not None for v in extra)
    assert [v.metadata["subject"] for v in extra] == [N_SUBJECTS, N_SUBJECTS + 1]
    test_subjects = {s for setting in ("intra", "inter") for s, _ in split_ids(setting, "test")}
    assert not test_subjects & {v.metadata["subject"] for v in extra}
    assert sample_subject(0, N_SUBJECTS).to_dict() != sample_subject(0, 0).to_dict()
    again = load_extra_patients(2, voxel_mm=2.0, cache_dir=tmp_path, progress=False)  # cached
    assert np.array_equal(again[1].data, extra[1].data)


def test_extra_scans_are_new_scans_of_training_subjects_never_a_test_volume(tmp_path: Path) -> None:
    from sono_mj.cohort import extra_scan_ids, generate_volume, load_extra_scans
    from sono_mj.cohort.splits import MAX_SCANS, cohort_ids, split_ids

    for setting in ("intra", "inter"):
        ids = extra_scan_ids(setting, 2)
        train_subjects = {s for s, _ in split_ids(setting, "train")}
        assert {s for s, _ in ids} == train_subjects and len(ids) == 2 * len(train_subjects)
        assert not set(ids) & set(cohort_ids())  # no cohort volume, hence no test volume
        assert {k for _, k in ids} == {MAX_SCANS, MAX_SCANS + 1}
    # inter-patient: the test subjects' anatomy gets no further scan
    assert not {s for s, _ in extra_scan_ids("inter", 1)} & {s for s, _ in split_ids("inter", "test")}
    with pytest.raises(ConfigurationError, match="extra scans"):
        extra_scan_ids("intra", -1)

    subject = extra_scan_ids("intra", 1)[0][0]
    (extra,) = [v for v in load_extra_scans("intra", 1, voxel_mm=2.0, cache_dir=tmp_path, progress=False)
                if v.metadata["subject"] == subject][:1]
    assert extra.metadata["scan"] == MAX_SCANS and extra.goal is not None
    cohort_scan = generate_volume(subject, 0, voxel_mm=2.0)
    # same anatomy under another set-up: the images differ
    assert extra.metadata["subject_params"] == cohort_scan.metadata["subject_params"]
    assert extra.data.shape != cohort_scan.data.shape or not np.array_equal(extra.data, cohort_scan.data)


def _toy_replay(n: int = 60) -> ReplayMemory:
    replay = ReplayMemory(200, (16, 16), 4, 1, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 255, (4, 16, 16), dtype=np.uint8)
    replay.start_episode(0, obs)
    for t in range(n):
        obs = np.concatenate([obs[1:], rng.integers(0, 255, (1, 16, 16), dtype=np.uint8)])
        replay.add(0, t % 10, float(rng.normal()), False, obs, (t * 3) % 10)
    return replay


def test_bf16_autocast_changes_rounding_not_the_update() -> None:
    losses = {}
    for amp in ("off", "bf16"):
        torch.manual_seed(0)
        net, target = SonoNet16(4, 10, 0.25), SonoNet16(4, 10, 0.25).eval()
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        out = dqn_update(net, target, opt, _toy_replay(), toy_cfg(amp=amp), torch.device("cpu"), 1e-3, margin_weight=1.0)
        losses[amp] = float(out["loss"])
    assert losses["bf16"] == pytest.approx(losses["off"], rel=0.05)
    assert losses["bf16"] != losses["off"]  # the forward passes did run in bfloat16


def test_channels_last_network_computes_the_same_q_values() -> None:
    torch.manual_seed(0)
    a = SonoNet16(4, 10, 0.5).eval()
    b = SonoNet16(4, 10, 0.5)
    b.load_state_dict(a.state_dict())
    b.channels_last().eval()
    x = torch.randint(0, 255, (3, 4, 64, 64), dtype=torch.uint8)
    assert torch.allclose(a(x), b(x), atol=1e-5)
    assert b.features[0].weight.is_contiguous(memory_format=torch.channels_last)


def test_learning_curve_and_final_test_split_evaluation(tmp_path: Path, monkeypatch) -> None:
    """curve.csv holds the greedy policy on the test and training volumes at every interval
    and the final test-split row; summary['test'] has greedy, random and expert on the
    protocol's cases (here the phantom stands in for both splits)."""
    import csv
    import json

    import sono_mj.env as env_module
    from sono_mj.phantom import phantom_volumes
    from train.dqn import main

    splits: list[str] = []

    def fake_default_volumes(setting="intra", split="train", voxel_mm=0.5, seed=0, extra_patients=0, extra_scans=0):
        splits.append(split)
        return phantom_volumes(2, voxel_mm=2.0)

    monkeypatch.setattr(env_module, "default_volumes", fake_default_volumes)
    run = tmp_path / "run"
    code = main(["--preset", "smoke", "--run-dir", str(run), "--no-progress", "--threads", "1", "--max-steps", "40",
                 "--pretrain-demos", "60", "--iterations", "20", "--curve-interval", "100", "--curve-volumes", "1",
                 "--eval-episodes", "0", "--test-eval-volumes", "2"])
    assert code == 0
    assert {"train", "test"} <= set(splits)
    rows = list(csv.DictReader((run / "curve.csv").open()))
    steps = [(int(r["global_step"]), r["split"]) for r in rows]
    assert steps == [(0, "test"), (0, "train"), (100, "test"), (100, "train"), (200, "test"), (200, "train"), (200, "test_final")]
    assert all(int(r["cases"]) == 3 for r in rows[:-1]) and int(rows[-1]["cases"]) == 6
    summary = json.loads((run / "summary.json").read_text())
    assert set(summary["test"]) == {"greedy", "random", "expert"}
    assert summary["test"]["expert"]["cases"] == 6 and summary["test"]["expert"]["success_rate"] > 0.5
    assert float(rows[-1]["success_rate"]) == summary["test"]["greedy"]["success_rate"]


def test_init_network_starts_the_run_from_the_given_weights(tmp_path: Path) -> None:
    from sono_mj.phantom import phantom_volumes
    from sono_mj.volume import save_volume
    from train.checkpoint import load_checkpoint
    from train.dqn import main

    torch.manual_seed(5)
    source = SonoNet16(4, 10, 0.25, aux_outputs=9, coord_conv=True)  # an imitator with an auxiliary head (left behind)
    torch.save({"net_config": source.config(), "state_dict": source.state_dict(), "image_shape": [32, 32], "frame_stack": 4},
               tmp_path / "imitator.pt")
    volume = str(save_volume(phantom_volumes(1)[0], tmp_path / "phantom.npz"))
    args = ["--preset", "smoke", "--volumes", volume, "--no-progress", "--threads", "1", "--pretrain-demos", "40",
            "--demo-init", "40", "--pretrain-updates", "2", "--iterations", "1", "--eval-episodes", "0", "--no-test-eval",
            "--checkpoint-keep", "10"]
    assert main([*args, "--run-dir", str(tmp_path / "run"), "--coord-conv", "--init-network", str(tmp_path / "imitator.pt")]) == 0
    state, _ = load_checkpoint(tmp_path / "run" / "checkpoints" / "pretrain_000000000")  # before the first update
    assert state["q_net"]["features.0.weight"].shape[1] == 6  # 4 frames + the row and column planes
    for key, value in state["q_net"].items():
        torch.testing.assert_close(value, source.state_dict()[key], msg=key)
    with pytest.raises(ConfigurationError, match=r"imitator\.pt.*width: 0\.25 there, 0\.5 here"):
        main([*args, "--run-dir", str(tmp_path / "other"), "--width", "0.5", "--coord-conv", "--init-network", str(tmp_path / "imitator.pt")])
    with pytest.raises(ConfigurationError, match=r"imitator\.pt.*coord_conv"):
        main([*args, "--run-dir", str(tmp_path / "plain"), "--init-network", str(tmp_path / "imitator.pt")])


def test_compression_augmentation_matches_the_images_of_a_pressing_probe() -> None:
    """``compress_rows`` on an undeformed image against the image the probe forms with
    the tissue compressed (``sono_mj.imaging.sample_image`` with the compression's depth
    map, an independent resampling of the volume): close, and far closer than no
    compression; ``compression_mm = 0`` leaves the augmentation's random stream as it was."""
    from sono_mj.compression import depth_map
    from sono_mj.imaging import LinearProbe, sample_image
    from sono_mj.phantom import phantom_volumes
    from train.augment import compress_rows

    volume = phantom_volumes(1, voxel_mm=1.0)[0]
    probe = LinearProbe(shape=(64, 64))
    plain = sample_image(volume, volume.goal, probe)
    errors = {}
    for delta_mm in (2.0, 5.0):
        pressed = sample_image(volume, volume.goal, probe, depth_map=depth_map(delta_mm * 1e-3, 0.030)).astype(np.float32)
        ours = compress_rows(torch.from_numpy(plain.astype(np.float32))[None, None], np.array([delta_mm]), 30.0, 80.0)[0, 0].numpy()
        rows = slice(0, 60)  # the last rows need tissue below the stored image
        errors[delta_mm] = (np.abs(ours[rows] - pressed[rows]).mean(), np.abs(plain[rows] - pressed[rows]).mean())
        assert errors[delta_mm][0] < 0.35 * errors[delta_mm][1], errors
    assert torch.equal(compress_rows(torch.ones(1, 2, 8, 3), np.array([0.0]), 30.0, 80.0), torch.ones(1, 2, 8, 3))  # no press
    states = torch.randint(0, 255, (4, 3, 16, 12), dtype=torch.uint8)
    assert torch.equal(Augmentation(compression_mm=0.0)(states, np.random.default_rng(3)), Augmentation()(states, np.random.default_rng(3)))
    pressed_states = Augmentation(compression_mm=5.0, code_rows=1)(states, np.random.default_rng(3))
    assert torch.equal(pressed_states[:, :, 0], states[:, :, 0]) and not torch.equal(pressed_states, Augmentation(code_rows=1)(states, np.random.default_rng(3)))


def test_compression_flag_alone_augments_the_learner_with_the_press_only() -> None:
    """``train.dqn --augment-compression-mm 5`` without ``--augment``: the learner's states are
    pressed as ``compress_rows`` presses them (the same indentations drawn) and nothing else
    changes (no gain, contrast, speckle or shift); the code row is kept; no flag, no augmentation."""
    from train.augment import compress_rows
    from train.dqn import learner_augmentation, resolve_config

    assert learner_augmentation(resolve_config({"preset": "quick"})) is None
    augmentation = learner_augmentation(resolve_config({"preset": "quick", "augment_compression_mm": 5.0}))
    states = torch.randint(1, 255, (6, 4, 17, 12), dtype=torch.uint8)
    got = augmentation(states, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    rng.uniform(size=12)  # the unit gains and contrasts still draw their 2 x 6 numbers first
    indentation = rng.uniform(0.0, 5.0, size=6)
    want = compress_rows(states[:, :, 1:].float() / 255.0, indentation, 30.0, 80.0).mul(255.0).round().clamp(0, 255).to(torch.uint8)
    assert torch.equal(got[:, :, 0], states[:, :, 0])
    assert torch.equal(got[:, :, 1:], want) and not torch.equal(got, states)
    full = learner_augmentation(resolve_config({"preset": "quick", "augment": True, "augment_compression_mm": 5.0}))
    assert (full.gain, full.speckle, full.compression_mm) == (1.25, 0.15, 5.0)

@pytest.mark.parametrize("field, value, message", [("compression_mm", -1.0, "compression_mm must be >= 0, got -1.0"),
                                                   ("gain", 0.8, "gain is a factor range"), ("shift", -2, "shift must be >= 0"),
                                                   ("image_depth_mm", 0.0, "image_depth_mm must be > 0")])
def test_augmentation_refuses_strengths_that_would_silently_do_something_else(field, value, message) -> None:
    """A negative indentation used to be a silent no-op, a gain below 1 a swapped range."""
    from train.augment import Augmentation

    with pytest.raises(ValueError, match=message):
        Augmentation(**{field: value})
    Augmentation(gain=1.0, contrast=1.0, speckle=0.0, shift=0, compression_mm=0.0)  # every transform off is fine


@pytest.mark.parametrize("flag, value, message", [("--augment-compression-mm", "-1", "--augment-compression-mm must be >= 0, got -1.0"),
                                                  ("--imitation-states", "0", "--imitation-states must be >= 1, got 0"),
                                                  ("--imitation-round-states", "-5", "--imitation-round-states must be >= 0")])
def test_dqn_refuses_negative_sizes_by_flag_before_any_work(tmp_path: Path, flag: str, value: str, message: str) -> None:
    from train.dqn import main

    with pytest.raises(SystemExit, match=message):
        main(["--preset", "smoke", "--run-dir", str(tmp_path / "run"), flag, value])
    assert not (tmp_path / "run").exists()


def test_press_force_reaches_the_training_episodes_only_and_needs_the_robot_free_simulator(tmp_path: Path) -> None:
    """``--press-force 0 5``: the training environments get the robot-free press range (the
    evaluations keep the paper's undeformed images, so the test split is measured as before);
    with the arm, or a range that is not one, the run stops before any work."""
    from train.dqn import env_kwargs, main, resolve_config

    cfg = resolve_config({"preset": "smoke", "press_force": (0.0, 5.0)})
    assert env_kwargs(cfg, "train")["robot_options"] == {"press_force": [0.0, 5.0]}
    assert "robot_options" not in env_kwargs(cfg, "test")
    assert "robot_options" not in env_kwargs(resolve_config({"preset": "smoke"}), "train")
    env = make_vector_env(cfg, "train", 1)
    try:
        env.reset(seed=[3])
        assert 0.0 <= env.envs[0].unwrapped.backend.press_force <= 5.0 and env.envs[0].unwrapped.backend.press_range == (0.0, 5.0)
    finally:
        env.close()
    for flags, message in ((["--robot", "iiwa", "--press-force", "0", "5"], "--press-force is the robot-free simulator's press"),
                           (["--press-force", "5", "1"], "--press-force is a range LOW HIGH")):
        with pytest.raises(SystemExit, match=message):
            main(["--preset", "smoke", "--run-dir", str(tmp_path / "run"), *flags])
        assert not (tmp_path / "run").exists()

"""train.supervised: the per-state figures against hand-made scores, the states and labels
it collects, and that the classifier fits what it is trained on."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import sono_mj  # noqa: F401
from sono_mj.phantom import phantom_volumes
from sono_mj.task import NUM_ACTIONS
from train.sononet import SonoNet16
from train.supervised import STATE_ARRAYS, FrameStacks, StateSet, action_metrics, collect_states, predict, train_classifier


def test_action_metrics_match_hand_counts() -> None:
    scores = np.full((4, 10), -1.0, np.float32)
    scores[0, 2] = 1.0  # expert 2
    scores[1, 4], scores[1, 6] = 1.0, 0.9  # expert 4, action 6 near-optimal
    scores[2, 0], scores[2, 3] = 1.0, 0.5  # expert 0; 3 improves but is not near-optimal
    scores[3, 8] = 1.0  # expert 8; 9 is its reverse
    data = {"scores": scores, "expert": scores.argmax(1), "offset_mm": np.array([[0, 5, 0], [0, 20, 0], [0, 30, 0], [0, -60, 0]], np.float32),
            "heading_deg": np.array([10.0, -100.0, 170.0, 90.0], np.float32)}
    m = action_metrics(np.array([2, 6, 3, 9]), data)
    assert m["accuracy"] == 0.25 and m["near_optimal"] == 0.5 and m["improving"] == 0.75 and m["opposite"] == 0.25
    assert m["by_dy_mm"][">50"] == {"states": 1, "accuracy": 0.0, "near_optimal": 0.0, "improving": 0.0, "opposite": 1.0}
    assert m["by_dy_mm"]["0-10"]["accuracy"] == 1.0
    assert m["by_heading"]["aligned <45"]["states"] == 1 and m["by_heading"]["transverse 45-135"]["states"] == 2
    assert m["by_heading"]["reversed >135"]["near_optimal"] == 0.0
    assert m["far_by_heading"]["transverse 45-135"] == {"states": 1, "accuracy": 0.0, "near_optimal": 0.0, "improving": 0.0, "opposite": 1.0}


@pytest.fixture(scope="module")
def env() -> gym.Env:
    return gym.make("SonoMJ/ProbeNav-v0", volumes=phantom_volumes(1, voxel_mm=2.0), image_shape=(32, 32), max_steps=20)


def test_collected_states_carry_the_expert_label_and_depend_on_the_seed(env: gym.Env) -> None:
    a = collect_states(env, 60, None, 0.5, seed=0, progress=False)
    b = collect_states(env, 60, None, 0.5, seed=0, progress=False)
    c = collect_states(env, 60, None, 0.5, seed=1, progress=False)
    assert a["obs"].shape == (60, 4, 32, 32) and a["obs"].dtype == np.uint8
    np.testing.assert_array_equal(a["expert"], a["scores"].argmax(1))
    np.testing.assert_array_equal(a["obs"], b["obs"])  # reproducible
    assert not np.array_equal(a["obs"], c["obs"])  # held-out states differ from the training ones
    # the label is the expert of this very state: re-scoring the first state gives it
    env.reset(seed=int(np.random.SeedSequence([3, 0, 0]).generate_state(1)[0]))
    assert int(np.argmax(env.unwrapped.expert_scores())) == int(a["expert"][0])


def test_classifier_fits_the_states_it_is_trained_on(env: gym.Env) -> None:
    torch.manual_seed(0)
    data = collect_states(env, 64, None, 0.5, seed=2, progress=False)
    net = SonoNet16(4, 10, 0.25)
    before = float(np.mean(predict(net, data["obs"]) == data["expert"]))
    losses = train_classifier(net, data, epochs=40, lr=3e-3, batch_size=16, seed=0, progress=False)
    after = float(np.mean(predict(net, data["obs"]) == data["expert"]))
    assert losses[-1] < 0.5 * losses[0]
    assert after >= 0.9 and after > before


def test_turned_round_turns_are_labelled_plus_rz_and_nothing_else_changes() -> None:
    from train.supervised import turn_round_labels

    data = {"expert": np.array([9, 8, 9, 2, 9, 1]), "heading_deg": np.array([170.0, -175.0, 100.0, 179.0, -151.0, 160.0])}
    np.testing.assert_array_equal(turn_round_labels(data, 150.0), [8, 8, 9, 2, 8, 1])
    np.testing.assert_array_equal(turn_round_labels(data, 0.0), data["expert"])  # off
    np.testing.assert_array_equal(data["expert"], [9, 8, 9, 2, 9, 1])  # the expert's own labels are kept


def test_a_longer_memory_reaches_the_network_and_the_evaluation(tmp_path) -> None:
    """``--frame-stack 8``: the states hold 8 frames, the saved network reads 8 and the
    protocol's environment hands it 8 (a 4-frame one would fail at its first layer)."""
    from eval.evaluate import evaluate
    from eval.policy import load_checkpoint_policy

    env8 = gym.make("SonoMJ/ProbeNav-v0", volumes=phantom_volumes(1, voxel_mm=2.0), image_shape=(32, 32), max_steps=10,
                    frame_stack=8, action_code=True)
    data = collect_states(env8, 12, None, 0.5, seed=0, progress=False)
    assert data["obs"].shape == (12, 8, 33, 32)
    # the oldest frames of a fresh episode repeat its first image; later ones are the moves made
    assert np.array_equal(data["obs"][0, 0], data["obs"][0, 7])
    assert not np.array_equal(data["obs"][8, 0], data["obs"][8, 7])
    net = SonoNet16(8, 10, 0.25, action_code=True)
    torch.save({"net_config": net.config(), "state_dict": net.state_dict(), "image_shape": [32, 32], "frame_stack": 8},
               tmp_path / "q_network.pt")
    policy = load_checkpoint_policy(tmp_path)
    assert policy.env_kwargs["frame_stack"] == 8 and policy.network.in_channels == 8
    result = evaluate([(policy, "checkpoint", "fs8")], volumes=phantom_volumes(1, voxel_mm=2.0), voxel_mm=2.0,
                      cases_per_volume=1, max_steps=5, progress=False)
    assert result.rows[0].summary["cases"] == 1


def test_dagger_states_grow_in_place_as_a_concatenation_would(env: gym.Env) -> None:
    first = collect_states(env, 20, None, 0.5, seed=3, progress=False)
    extra = collect_states(env, 15, None, 0.5, seed=4, progress=False)
    states = StateSet(first, capacity=40)
    before = states.arrays["frames"]
    states.append(extra)
    data = states.view()
    for key in STATE_ARRAYS:
        np.testing.assert_array_equal(data[key], np.concatenate([first[key], extra[key]]))
    # the stacks too: the appended episode starts are offset by the 20 states held
    np.testing.assert_array_equal(data["obs"], np.concatenate([np.asarray(first["obs"]), np.asarray(extra["obs"])]))
    np.testing.assert_array_equal(data["obs"].episode_start[20:], extra["obs"].episode_start + 20)
    assert states.arrays["frames"] is before and np.shares_memory(data["obs"].frames, before)  # no copy
    with pytest.raises(ValueError, match="exceed the capacity 40"):
        states.append(extra)


def test_the_frame_store_rebuilds_the_envs_observations_across_episodes() -> None:
    """Each state's newest frame is stored once; the stacks rebuilt from them are the
    environment's own observations, byte for byte, across episode boundaries (the reset
    frame repeated at the start of an episode), in about 1/K of the memory."""
    volumes = phantom_volumes(1, voxel_mm=2.0)

    def make() -> gym.Env:
        return gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, image_shape=(32, 32), max_steps=12, frame_stack=8, action_code=True)

    n, seed = 50, 5
    actions = np.random.default_rng(11).integers(NUM_ACTIONS, size=n)
    moves = iter(actions)
    data = collect_states(make(), n, lambda obs: int(next(moves)), 0.0, seed=seed, progress=False)

    # the reference: the environment's observations under the same seeds and actions
    env = make()
    reference, episode, steps, longest = [], 0, 0, 0
    obs, _ = env.reset(seed=int(np.random.SeedSequence([3, seed, 0]).generate_state(1)[0]))
    for action in actions:
        reference.append(obs.copy())
        longest = max(longest, steps)
        obs, _, terminated, truncated, _ = env.step(int(action))
        steps += 1
        if terminated or truncated:
            episode, steps = episode + 1, 0
            obs, _ = env.reset(seed=int(np.random.SeedSequence([3, seed, episode]).generate_state(1)[0]))
    reference = np.stack(reference)
    assert episode >= 3 and longest >= 8  # several boundaries, and states whose 8 frames are all moves
    stacks = data["obs"]
    assert isinstance(stacks, FrameStacks) and stacks.shape == reference.shape == (n, 8, 33, 32) and stacks.dtype == np.uint8
    assert np.asarray(stacks).tobytes() == reference.tobytes()
    for i in range(n):
        assert stacks[i].tobytes() == reference[i].tobytes()
    index = np.array([3, 0, 49, 12, 12, -1])
    np.testing.assert_array_equal(stacks[index], reference[index])
    np.testing.assert_array_equal(stacks[-7:], reference[-7:])
    np.testing.assert_array_equal(stacks[5:40:3], reference[5:40:3])
    np.testing.assert_array_equal(stacks[7, 2], reference[7, 2])
    np.testing.assert_array_equal(stacks.window(-7), reference[-7:])  # a lazy tail reads the frames before it
    assert len(stacks.window(-7)) == 7 and np.shares_memory(stacks.window(-7).frames, stacks.frames)
    with pytest.raises(IndexError):
        stacks[n]
    # memory: one frame (and one index) per state instead of 8
    full = n * 8 * 33 * 32
    assert stacks.nbytes == n * 33 * 32 + n * 8 and stacks.nbytes < 1.01 * full / 8


def test_a_killed_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch, capsys, request) -> None:
    """A run checkpoints after every round; killed in round 2 and resumed, it ends with the
    uninterrupted run's network (bit for bit), per-round figures and evaluation; a resume
    with other arguments or without a checkpoint is refused."""
    import train.supervised as sup

    threads = torch.get_num_threads()  # --threads 1 (a tiny network: 8x less CPU on a busy machine) is set process-wide
    request.addfinalizer(lambda: torch.set_num_threads(threads))

    volumes = phantom_volumes(1, voxel_mm=2.0)

    def phantom_env(args, split, **extra):
        return gym.make("SonoMJ/ProbeNav-v0", volumes=volumes, image_shape=tuple(args.image_shape), frame_stack=args.frame_stack,
                        action_code=args.action_code, max_steps=10, mode="train")

    def fake_closed_loop(net, setting, split, *args, **kwargs):
        return {"split": split, "weight_sum": float(sum(v.double().sum() for v in net.state_dict().values()))}

    monkeypatch.setattr(sup, "make_env", phantom_env)
    monkeypatch.setattr(sup, "closed_loop", fake_closed_loop)
    flags = ["--image-shape", "32", "32", "--frame-stack", "4", "--action-code", "--width", "0.25", "--states", "40",
             "--test-states", "16", "--heldout-states", "16", "--dagger-rounds", "2", "--dagger-states", "16", "--epochs", "2",
             "--dagger-epochs", "1", "--batch-size", "8", "--augment", "--threads", "1", "--no-progress"]
    full, killed = tmp_path / "full", tmp_path / "killed"
    assert sup.main([*flags, "--out", str(full)]) == 0

    class Killed(Exception):
        pass

    real_collect = sup.collect_states

    def collect_until_round_2(env, num_states, behaviour, expert_prob, seed, progress=True, desc="states"):
        if desc == "DAgger round 2":  # killed while collecting round 2: rounds 0 and 1 are checkpointed
            raise Killed
        return real_collect(env, num_states, behaviour, expert_prob, seed, progress, desc)

    monkeypatch.setattr(sup, "collect_states", collect_until_round_2)
    with pytest.raises(Killed):
        sup.main([*flags, "--out", str(killed)])
    monkeypatch.setattr(sup, "collect_states", real_collect)
    checkpoint = torch.load(killed / "checkpoint.pt", weights_only=False)
    assert checkpoint["round"] == 1 and checkpoint["states_file"] == "checkpoint-states-round1.npz"
    assert sorted(p.name for p in killed.glob("checkpoint*")) == ["checkpoint-states-round1.npz", "checkpoint.pt"]  # the latest only
    assert not (killed / "q_network.pt").exists()

    with pytest.raises(SystemExit):
        sup.main([*flags, "--out", str(killed), "--resume", "--states", "41", "--seed", "3"])
    err = capsys.readouterr().err
    assert "--seed 0 there, 3 here" in err and "--states 40 there, 41 here" in err and str(killed / "checkpoint.pt") in err
    with pytest.raises(SystemExit):
        sup.main([*flags, "--out", str(tmp_path / "none"), "--resume"])
    assert f"no checkpoint {tmp_path / 'none' / 'checkpoint.pt'}" in capsys.readouterr().err

    assert sup.main([*flags, "--out", str(killed), "--resume"]) == 0
    a, b = (torch.load(run / "q_network.pt", weights_only=True)["state_dict"] for run in (full, killed))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ra, rb = (json.loads((run / "supervised.json").read_text()) for run in (full, killed))
    assert rb["resumed_after_rounds"] == [1] and "resumed_after_rounds" not in ra
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in ra["rounds"]]
    assert [r["round"] for r in ra["rounds"]] == [0, 1, 2] and strip == [{k: v for k, v in r.items() if k != "seconds"} for r in rb["rounds"]]
    assert ra["closed_loop"] == rb["closed_loop"]
    assert {k: v for k, v in ra["args"].items() if k != "out"} == {k: v for k, v in rb["args"].items() if k != "out"}
    # the finished run keeps its checkpoint: the last round's states, for re-scoring
    checkpoint = torch.load(killed / "checkpoint.pt", weights_only=False)
    assert checkpoint["round"] == 2
    with np.load(killed / checkpoint["states_file"]) as z:
        assert z["train.frames"].shape == (72, 33, 32) and z["test.frames"].shape == (16, 33, 32)


def test_init_network_with_another_memory_is_refused_naming_the_file(tmp_path, capsys) -> None:
    from train.supervised import main

    net = SonoNet16(4, 10, 0.25, action_code=True)
    path = tmp_path / "q_network.pt"
    torch.save({"net_config": net.config(), "state_dict": net.state_dict()}, path)
    with pytest.raises(SystemExit):
        main(["--init", str(path), "--frame-stack", "16", "--action-code", "--out", str(tmp_path / "run")])
    assert f"--init {path}: the network reads 4 frames" in capsys.readouterr().err


def test_robot_flag_images_the_states_at_the_arms_pose_and_evaluates_with_it(monkeypatch) -> None:
    """``--robot iiwa``: the collected states are the arm's (the probe presses, the tissue
    under it is compressed, so the images differ from robot none at the same seed), and
    the closed-loop evaluation moves the probe with the arm too."""
    import eval.evaluate
    from train.supervised import build_parser, closed_loop, make_env

    volumes = phantom_volumes(1, voxel_mm=2.0)
    states = {}
    for robot in ("none", "iiwa"):
        args = build_parser().parse_args(["--robot", robot, "--image-shape", "32", "32"])
        env = make_env(args, "train", volumes=volumes, max_steps=6)
        assert env.unwrapped.robot == robot
        states[robot] = collect_states(env, 6, None, 1.0, seed=0, progress=False)
        env.close()
    np.testing.assert_array_equal(states["none"]["expert"][:1], states["iiwa"]["expert"][:1])  # same start, same label
    assert not np.array_equal(states["none"]["obs"], states["iiwa"]["obs"])  # but compressed images

    seen = {}

    def fake_evaluate(policies, **kwargs):
        seen.update(kwargs)
        raise RuntimeError("stop here")

    monkeypatch.setattr(eval.evaluate, "evaluate", fake_evaluate)
    with pytest.raises(RuntimeError, match="stop here"):
        closed_loop(SonoNet16(4, 10, 0.25), "intra", "test", 2.0, (32, 32), 1, False, robot="iiwa")
    assert seen["robot"] == "iiwa"


@pytest.mark.parametrize("augment", [False, True])
def test_compression_reaches_the_classifier_alone_as_the_press_only_or_with_the_rest(monkeypatch, augment) -> None:
    """``--augment-compression-mm`` alone presses the classifier's states and changes nothing
    else, as ``train.dqn``'s flag does (the same rule, ``train.augment.training_augmentation``);
    with ``--augment`` the press joins gain, contrast, speckle and shifts."""
    import train.augment
    from train.dqn import learner_augmentation, resolve_config

    seen = []
    real = train.augment.Augmentation

    def recording(*args, **kwargs):
        seen.append(real(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(train.augment, "Augmentation", recording)
    data = {"obs": np.zeros((8, 4, 16, 16), np.uint8), "expert": np.zeros(8, np.int64), "goal_in_probe": np.zeros((8, 7), np.float32)}
    train_classifier(SonoNet16(4, 10, 0.25), data, epochs=1, lr=1e-3, batch_size=4, seed=0, progress=False, augment=augment,
                     code_rows=1, compression_mm=5.0)
    assert len(seen) == 1 and seen[0].compression_mm == 5.0
    assert (seen[0].gain, seen[0].speckle, seen[0].shift) == ((1.25, 0.15, 2) if augment else (1.0, 0.0, 0))
    assert seen[0] == learner_augmentation(resolve_config({"preset": "quick", "augment": augment, "augment_compression_mm": 5.0}))


def test_own_volumes_train_without_a_test_split_and_the_closed_loop_runs_on_them(tmp_path, monkeypatch, one_torch_thread) -> None:
    """``--volumes``: states come from the files (not the cohort), no test states are
    collected or scored, and the closed loop evaluates the training split of those files
    only; ``--no-closed-loop`` skips it."""
    import train.supervised as sup
    from sono_mj.volume import save_volume

    path = str(save_volume(phantom_volumes(1, voxel_mm=2.0)[0], tmp_path / "phantom.npz"))
    made, evaluated = [], []
    real_make_env = sup.make_env

    def recording_env(args, split, **extra):
        env = real_make_env(args, split, **extra)
        made.append((split, env.unwrapped.num_volumes))
        return env

    monkeypatch.setattr(sup, "make_env", recording_env)
    monkeypatch.setattr(sup, "closed_loop", lambda net, setting, split, *a: evaluated.append((split, a[-1])) or {"split": split})
    flags = ["--volumes", path, "--image-shape", "32", "32", "--width", "0.25", "--states", "24", "--heldout-states", "8",
             "--epochs", "1", "--batch-size", "8", "--threads", "1", "--no-progress"]
    assert sup.main([*flags, "--out", str(tmp_path / "a")]) == 0
    assert made == [("train", 1)] and evaluated == [("train", [path])]  # the file's one volume, not the cohort's split
    report = json.loads((tmp_path / "a" / "supervised.json").read_text())
    assert report["rounds"][0]["test"] is None and report["rounds"][0]["train_heldout"]["accuracy"] >= 0
    evaluated.clear()
    assert sup.main([*flags, "--out", str(tmp_path / "b"), "--no-closed-loop"]) == 0
    assert evaluated == [] and "closed_loop" not in json.loads((tmp_path / "b" / "supervised.json").read_text())
    with pytest.raises(SystemExit):
        sup.main([*flags, "--extra-patients", "2", "--out", str(tmp_path / "c")])

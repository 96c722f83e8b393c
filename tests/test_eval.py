"""Evaluation (Table I) and headless rendering (Fig. 5 panels): eval/."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from eval.evaluate import TestCase as EvalCase
from eval.evaluate import case_seed, evaluate, make_cases, make_env, markdown_table, write_outputs
from eval.metrics import episode_metrics, image_ssim, is_success, mean_std, success_interval, summarise
from eval.policy import ExpertPolicy, RandomPolicy, parse_checkpoint_spec
from sono_mj.phantom import make_phantom
from sono_mj.pose import ProbePose, rotation_about

COLUMNS = ("pose_improvement", "position_error_mm", "orientation_error_deg", "ssim", "steps")


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """Checkpoint policies set torch's CPU threads (process-wide); leave them as found."""
    try:
        import torch
    except ImportError:
        yield
        return
    before = torch.get_num_threads()
    yield
    if torch.get_num_threads() != before:
        torch.set_num_threads(before)


@pytest.fixture(scope="module")
def volumes():
    """Two phantom 'test volumes' at 2 mm voxels (fast)."""
    return [make_phantom(voxel_mm=2.0, seed=s) for s in range(2)]


@pytest.fixture(scope="module")
def baseline_eval(volumes):
    return evaluate(
        [(RandomPolicy(), "random", "baseline"), (ExpertPolicy(), "expert", "baseline")],
        volumes=volumes, cases_per_volume=3, seed=0, progress=False,
    )


def _assert_finite_row(summary: dict) -> None:
    for column in COLUMNS:
        assert math.isfinite(summary[column]["mean"]) and math.isfinite(summary[column]["std"]), column
    assert 0.0 <= summary["success_rate"] <= 1.0


# -- metrics ---------------------------------------------------------------------------
def test_ssim_of_goal_image_with_itself_is_one(volumes):
    env = make_env(volumes=volumes)
    env.reset(seed=0, options={"volume_index": 0})
    goal = env.unwrapped.goal_image()
    assert image_ssim(goal, goal) == pytest.approx(1.0, abs=1e-12)
    assert image_ssim(np.zeros((20, 20), np.uint8), np.zeros((20, 20), np.uint8)) == pytest.approx(1.0, abs=1e-12)
    assert image_ssim(env.unwrapped.image, goal) < 0.9
    with pytest.raises(ValueError):
        image_ssim(goal, goal[:-1])
    env.close()


def test_episode_metrics_use_pose_errors_of_the_achieved_pose():
    goal = ProbePose.upright([0.05, 0.08, 0.07], yaw=0.3)
    achieved = ProbePose(goal.position + [0.003, 0.0, 0.004], goal.rotation @ rotation_about("x", np.deg2rad(6.0)))
    image = (np.arange(400).reshape(20, 20) % 251).astype(np.uint8)
    m = episode_metrics(step_improvements=[1.0, 0.5, -0.5], achieved=achieved, goal=goal, final_image=image,
                        goal_image=image, start=goal.with_position(goal.position + [0.02, 0, 0]))
    assert m.position_error_mm == pytest.approx(5.0)
    assert m.orientation_error_deg == pytest.approx(6.0)
    assert m.start_position_error_mm == pytest.approx(20.0)
    assert m.pose_improvement == pytest.approx(1.0 / 3.0)
    assert m.steps == 3 and m.success and m.ssim == pytest.approx(1.0)
    assert not is_success(10.0, 0.0) and not is_success(0.0, 10.0) and is_success(9.99, 9.99)
    assert mean_std([1.0, 3.0]) == pytest.approx((2.0, math.sqrt(2.0)))
    assert mean_std([4.0]) == (4.0, 0.0)
    row = summarise([m, m])
    assert row["success_rate"] == 1.0 and row["position_error_mm"]["std"] == 0.0
    assert row["success_ci95"] == pytest.approx(success_interval(2, 2))


def test_success_interval_is_wilsons_score_interval():
    # hand-computed: (p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z = 1.959964
    assert success_interval(5, 24) == pytest.approx([0.0924, 0.4047], abs=1e-4)
    assert success_interval(0, 24) == pytest.approx([0.0, 0.1380], abs=1e-4)
    assert success_interval(24, 24) == pytest.approx([0.8620, 1.0], abs=1e-4)


def _greedy_rollout(env, network, case) -> tuple[int, float, float]:
    """Reference for a checkpoint's row: the argmax of ``network`` stepped by hand from the
    case's start, to the test-time end; ``(steps, final position error mm, orientation
    error deg)`` as the environment reports them."""
    import torch

    obs, _ = env.reset(seed=case.seed, options={"volume_index": case.volume_index})
    network.eval()
    steps = 0
    while True:
        with torch.no_grad():
            action = int(network(torch.as_tensor(obs[None])).argmax(1)[0])
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            return steps, float(info["position_error_mm"]), float(info["orientation_error_deg"])


def _assert_row_is_the_greedy_rollout(row, env, network) -> None:
    """Every case of ``row`` (steps, final errors, success) and the row's means equal the
    hand rollout of ``network``."""
    assert row.cases
    for case in row.cases:
        steps, pos, ori = _greedy_rollout(env, network, EvalCase(case.volume_index, case.case, case.seed))
        assert case.steps == steps
        assert case.position_error_mm == pytest.approx(pos, abs=1e-9)
        assert case.orientation_error_deg == pytest.approx(ori, abs=1e-6)
        assert case.success == (pos < 10.0 and ori < 10.0)
    assert row.summary["position_error_mm"]["mean"] == pytest.approx(np.mean([c.position_error_mm for c in row.cases]))
    assert row.summary["steps"]["mean"] == pytest.approx(np.mean([c.steps for c in row.cases]))


# -- the protocol ------------------------------------------------------------------------
def test_case_seeds_depend_only_on_seed_volume_and_case():
    cases = make_cases(8, 3, seed=0)
    assert len(cases) == 24 and len({c.seed for c in cases}) == 24
    assert [(c.volume_index, c.case) for c in cases[:4]] == [(0, 0), (0, 1), (0, 2), (1, 0)]
    # a case keeps its seed whatever the size of the table (a 4-volume quick look starts
    # where the full table does), and another protocol seed gives other starts
    by_key = {(c.volume_index, c.case): c.seed for c in cases}
    assert all(by_key[(c.volume_index, c.case)] == c.seed for c in make_cases(4, 2, seed=0))
    assert all(a.seed != b.seed for a, b in zip(make_cases(8, 3, seed=1), cases))
    # pinned: the start seeds of the committed tables (results/*/table.json "start_seeds")
    assert [c.seed for c in cases[:4]] == [2968811710, 3831201730, 2926792190, 3964924996]
    assert by_key[(2, 1)] == 1961547765


def test_baselines_every_column_finite_expert_high_random_low(baseline_eval):
    random_row, expert_row = baseline_eval.rows
    assert [r.summary["cases"] for r in baseline_eval.rows] == [6, 6]
    for row in baseline_eval.rows:
        _assert_finite_row(row.summary)
    # measured on the 2 phantom volumes x 3 starts: expert 6/6, random 0/6
    assert expert_row.summary["success_rate"] >= 5 / 6
    assert random_row.summary["success_rate"] <= 1 / 6
    assert expert_row.summary["position_error_mm"]["mean"] < 3.0
    assert expert_row.summary["orientation_error_deg"]["mean"] < 3.0
    assert expert_row.summary["pose_improvement"]["mean"] > 0.3 > abs(random_row.summary["pose_improvement"]["mean"])
    assert expert_row.summary["ssim"]["mean"] > random_row.summary["ssim"]["mean"]
    # both rows start from the same poses
    starts = [[(c.start_position_error_mm, c.start_orientation_error_deg) for c in r.cases] for r in baseline_eval.rows]
    assert starts[0] == starts[1]
    assert all(c.final_event in ("step_size_zero", "out_of_patient", "max_steps") for r in baseline_eval.rows for c in r.cases)


def test_final_errors_match_the_environment(volumes):
    env = make_env(volumes=volumes)
    case = EvalCase(1, 0, case_seed(0, 1, 0))
    from eval.evaluate import run_episode

    infos = []
    m = run_episode(env, ExpertPolicy(), case, on_step=lambda e, o, info, a: infos.append(info))
    assert len(infos) == m.steps + 1
    assert m.position_error_mm == pytest.approx(infos[-1]["position_error_mm"], abs=1e-9)
    assert m.orientation_error_deg == pytest.approx(infos[-1]["orientation_error_deg"], abs=1e-6)
    assert m.success == bool(infos[-1]["is_success"])
    env.close()


def test_tables_markdown_and_json(baseline_eval, tmp_path):
    md, js = write_outputs(baseline_eval, tmp_path / "out")
    text = md.read_text()
    assert "| Random |" in text and "| Expert (oracle) |" in text and "SonoRL w/ conf (paper)" in text
    assert "100 % (6/6) [61-100 %]" in text
    data = json.loads(js.read_text())
    assert data["protocol"]["cases"] == 6 and len(data["protocol"]["start_seeds"]) == 6
    assert [r["label"] for r in data["rows"]] == ["Random", "Expert (oracle)"]
    assert len(data["rows"][1]["cases"]) == 6
    assert markdown_table(baseline_eval).count("\n| ") >= 5


def test_cli_writes_both_tables(volumes, tmp_path, monkeypatch):
    import eval.evaluate as ev

    real = ev.make_env
    monkeypatch.setattr(ev, "make_env", lambda setting, robot, vols, voxel_mm, max_steps, **kw: real(setting, robot, volumes, voxel_mm, max_steps, **kw))
    assert ev.main(["--policy", "expert", "--cases-per-volume", "1", "--max-volumes", "1", "--out", str(tmp_path), "--no-progress"]) == 0
    data = json.loads((tmp_path / "table.json").read_text())
    assert data["protocol"]["cases"] == 1 and data["rows"][0]["label"] == "Expert (oracle)"
    assert (tmp_path / "table.md").exists()


def test_ssim_is_measured_on_150_by_150_images_whatever_the_observation(volumes):
    from eval.evaluate import ssim_images

    env = make_env(volumes=volumes, image_shape=(32, 32))
    _, info = env.reset(seed=0, options={"volume_index": 0})
    final, goal = ssim_images(env.unwrapped, ProbePose.from_matrix(info["probe_pose"]), ProbePose.from_matrix(info["goal_pose"]))
    assert final.shape == goal.shape == (150, 150) and env.unwrapped.image.shape == (32, 32)
    env.close()


def test_a_file_that_is_not_a_trained_network_is_refused(tmp_path):
    """One loader, one format: no guessing among key names; the error names the file."""
    torch = pytest.importorskip("torch")
    from eval.policy import load_checkpoint_policy
    from sono_mj.exceptions import ConfigurationError

    torch.save({"model": {"w": torch.zeros(1)}}, tmp_path / "other.pt")
    with pytest.raises(ConfigurationError, match=r"other\.pt.*missing net_config, state_dict"):
        load_checkpoint_policy(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="no q_network.pt and no checkpoints/latest"):
        load_checkpoint_policy(tmp_path)


def test_checkpoint_spec_parsing(tmp_path):
    assert parse_checkpoint_spec("w/ conf=runs/a") == ("w/ conf", "runs/a")
    assert parse_checkpoint_spec("runs/a") == (None, "runs/a")


def test_smoke_checkpoint_row_is_its_greedy_rollout(volumes, tmp_path):
    torch = pytest.importorskip("torch")
    save_checkpoint = pytest.importorskip("train.checkpoint").save_checkpoint
    SonoNet16 = pytest.importorskip("train.sononet").SonoNet16
    from eval.policy import load_checkpoint_policy

    torch.manual_seed(0)
    net = SonoNet16(in_channels=4, num_outputs=10, width=0.25)
    with torch.no_grad():  # an untrained network acts alike everywhere: make it prefer moving (+x', +y')
        net.adaptation[-1].bias.add_(torch.tensor([3.0, 0, 2.9, 0, 0, 0, 0, 0, 0, 0]))
    # a run's final network file, as train.dqn writes it
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"net_config": net.config(), "state_dict": net.state_dict(), "image_shape": [32, 32], "frame_stack": 4}, run / "q_network.pt")
    # and a training checkpoint directory
    state = {"q_net": net.state_dict(), "target_net": net.state_dict(), "net_config": net.config(),
             "config": {"conf": True, "image_shape": (32, 32), "frame_stack": 4, "probe": "linear"}}
    ckpt = save_checkpoint(tmp_path / "run2", "step_000000030", state, None)

    p1 = load_checkpoint_policy(run, label="smoke")
    p2 = load_checkpoint_policy(tmp_path / "run2")  # run dir -> checkpoints/latest
    p3 = load_checkpoint_policy(ckpt)
    assert p1.env_kwargs["image_shape"] == (32, 32) and p2.env_kwargs["image_shape"] == (32, 32)
    assert p2.label == "SonoRL w/ conf" and p1.label == "smoke"
    obs = np.random.default_rng(0).integers(0, 255, size=(4, 32, 32), dtype=np.uint8)
    assert p1.act(obs, None) == p2.act(obs, None) == p3.act(obs, None)
    result = evaluate([(p1, "checkpoint", str(run))], volumes=volumes, cases_per_volume=2, max_volumes=2,
                      max_steps=15, progress=False)
    assert result.rows[0].summary["cases"] == 4 and result.rows[0].summary["steps"]["mean"] <= 15
    env = make_env(volumes=volumes, max_steps=15, image_shape=(32, 32))
    _assert_row_is_the_greedy_rollout(result.rows[0], env, net)
    env.close()


# -- rendering ----------------------------------------------------------------------------
PROBE_RGB = np.array([217, 0, 217])


def _probe_pixels(region: np.ndarray, tol: int) -> int:
    return int(np.sum(np.all(np.abs(region.astype(int) - PROBE_RGB) <= tol, axis=-1)))


def test_render_headless_video_decodes_with_probe_visible(volumes, tmp_path, monkeypatch):
    import imageio.v3 as iio

    from eval.render import VideoWriter, record_rollout, write_gif, write_sheet

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = make_env(volumes=volumes, max_steps=6)
    video = VideoWriter(tmp_path / "rollout.mp4", fps=4)
    frames: list[np.ndarray] = []

    def both(frame):
        frames.append(frame)
        video(frame)

    try:
        record = record_rollout(env, ExpertPolicy(), EvalCase(0, 0, case_seed(0, 0, 0)), on_frame=both,
                                size=(640, 352), keep_width=320, progress=False)
    finally:
        video.close()
        env.close()
    assert record.frames == record.metrics.steps + 1 == 7
    decoded = list(iio.imiter(tmp_path / "rollout.mp4"))
    assert len(decoded) == 7
    assert all(f.shape == (352, 640, 3) for f in decoded)
    r0, r1, c0, c1 = record.boxes["scene"]
    for frame in (frames[0], frames[-1], decoded[-1]):
        scene = frame[r0:r1, c0:c1]
        assert scene.std() > 20.0  # not blank
    # the probe (magenta body) is drawn in the 3-D panel and nowhere in the goal image
    assert _probe_pixels(frames[-1][r0:r1, c0:c1], tol=40) > 30
    g0, g1, h0, h1 = record.boxes["goal"]
    assert _probe_pixels(frames[-1][g0:g1, h0:h1], tol=40) == 0
    # it moves with the probe
    assert not np.array_equal(frames[0][r0:r1, c0:c1], frames[-1][r0:r1, c0:c1])

    gif = write_gif(tmp_path / "r.gif", record.kept, fps=4)
    gif_frames = iio.imread(gif, index=None)
    assert gif_frames.shape[0] == 7 and gif_frames.shape[2] == 320
    sheet = iio.imread(write_sheet(tmp_path / "s.png", record.kept, count=4, columns=2))
    assert sheet.shape[0] > 2 * record.kept[0].shape[0] and sheet.shape[1] > 2 * 320


def test_configure_gl_keeps_an_explicit_choice(monkeypatch):
    from eval.render import configure_gl

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert configure_gl() == "osmesa"


def test_configure_gl_falls_back_from_egl_to_osmesa(monkeypatch):
    import sys

    import eval.render as render

    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):  # restored afterwards, whatever configure_gl sets
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)  # as before MuJoCo is imported
    tried = []
    monkeypatch.setattr(render, "_gl_works", lambda backend: tried.append(backend) or backend == "osmesa")
    assert render.configure_gl() == "osmesa"
    assert tried == ["egl", "osmesa"]
    assert render.os.environ["MUJOCO_GL"] == "osmesa"


def test_render_with_the_iiwa_shows_the_mujoco_scene():
    """With the robot the 3-D panel is the backend's MuJoCo view (skipped without the iiwa backend or GL)."""
    pytest.importorskip("sono_mj.backends.iiwa")
    from eval.render import record_rollout

    env = make_env(volumes=[make_phantom(voxel_mm=2.0, seed=0)], robot="iiwa", max_steps=3)
    frames: list[np.ndarray] = []
    try:
        record = record_rollout(env, ExpertPolicy(), EvalCase(0, 0, case_seed(0, 0, 0)), on_frame=frames.append,
                                size=(640, 352), keep_width=None, progress=False, confidence=False)
    finally:
        env.close()
    if record.scene != "backend":
        pytest.skip("the iiwa backend could not render off-screen here")
    assert record.frames == record.metrics.steps + 1 == len(frames) == 4
    assert all(f.shape == (352, 640, 3) for f in frames)
    r0, r1, c0, c1 = record.boxes["scene"]
    first, last = frames[0][r0:r1, c0:c1], frames[-1][r0:r1, c0:c1]
    assert last.std() > 20.0  # not blank
    assert not np.array_equal(first, last)  # the arm moved the probe
    assert np.isfinite(record.metrics.position_error_mm)


def test_signed_colours_and_frame_selection():
    from eval.panels import NEGATIVE, NEUTRAL, POSITIVE, contact_sheet, select_frames, signed_colour

    assert signed_colour(0.3) == POSITIVE and signed_colour(-0.01) == NEGATIVE
    assert signed_colour(0.0) == NEUTRAL and signed_colour(None) == NEUTRAL and signed_colour(float("nan")) == NEUTRAL
    assert select_frames(6, 55) == [0, 11, 22, 32, 43, 54]
    assert select_frames(6, 3) == [0, 1, 2] and select_frames(3, 0) == []
    sheet = contact_sheet([np.zeros((10, 20, 3), np.uint8)] * 5, columns=2, margin=2)
    assert sheet.shape == (3 * 10 + 4 * 2, 2 * 20 + 3 * 2, 3)


def test_a_checkpoint_trained_by_train_dqn_evaluates(volumes, tmp_path):
    """The trainer's own smoke run (on two phantom files) -> eval.evaluate rows with finite columns."""
    dqn = pytest.importorskip("train.dqn")
    from eval.policy import load_checkpoint_policy
    from sono_mj.volume import save_volume

    files = [str(save_volume(v, tmp_path / f"{v.name}.npz")) for v in volumes]
    run = tmp_path / "smoke"
    argv = ["--preset", "smoke", "--run-dir", str(run), "--volumes", *files, "--eval-episodes", "0", "--no-progress", "--threads", "1"]
    assert dqn.main(argv) == 0
    policy = load_checkpoint_policy(run)
    assert policy.label == "SonoRL w/o conf" and policy.env_kwargs["image_shape"] == (32, 32)
    result = evaluate([(policy, "checkpoint", str(run)), (ExpertPolicy(), "expert", "baseline")], volumes=volumes,
                      cases_per_volume=1, max_steps=20, progress=False)
    assert [row.summary["cases"] for row in result.rows] == [2, 2]
    # the row is the network train.dqn wrote, rebuilt here from its file by hand
    import torch
    from train.sononet import SonoNet16

    blob = torch.load(run / "q_network.pt", weights_only=True)
    net = SonoNet16(**blob["net_config"])
    net.load_state_dict(blob["state_dict"])
    env = make_env(volumes=volumes, max_steps=20, image_shape=(32, 32))
    _assert_row_is_the_greedy_rollout(result.rows[0], env, net)
    env.close()


def _cached_cohort(voxel_mm: float = 1.0) -> bool:
    try:
        from sono_mj.cohort import cohort_dir
    except ImportError:
        return False
    try:
        manifest = json.loads((cohort_dir(0, voxel_mm) / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(manifest.get("complete"))


@pytest.mark.skipif(not _cached_cohort(1.0), reason="the 1 mm cohort is not in the cache (python -m sono_mj.cohort build --voxel-mm 1)")
def test_expert_high_random_low_on_the_cohort_test_volumes():
    """The intra-patient test split of the synthetic cohort (1 mm voxels), one start per volume.

    Measured with the full protocol (3 starts, 24 cases): expert 24/24 in both settings
    (0.43 mm / 0.55 deg mean final error intra), random 0/24.
    """
    result = evaluate([(RandomPolicy(), "random", "baseline"), (ExpertPolicy(), "expert", "baseline")],
                      setting="intra", voxel_mm=1.0, cases_per_volume=1, progress=False)
    random_row, expert_row = result.rows
    assert result.protocol["data"] == "synthetic cohort" and expert_row.summary["cases"] == 8
    for row in result.rows:
        _assert_finite_row(row.summary)
    assert expert_row.summary["success_rate"] >= 7 / 8
    assert random_row.summary["success_rate"] <= 1 / 8
    assert expert_row.summary["position_error_mm"]["mean"] < 2.0


def test_render_cli_writes_video_gif_and_sheet(tmp_path, monkeypatch):
    import imageio.v3 as iio

    from eval.render import main

    monkeypatch.delenv("DISPLAY", raising=False)
    out = tmp_path / "r.mp4"
    argv = ["--policy", "expert", "--phantom", "1", "--max-steps", "3", "--size", "640", "352", "--out", str(out),
            "--gif", "--sheet", str(tmp_path / "s.png"), "--sheet-frames", "2", "--gif-width", "320", "--no-progress"]
    assert main(argv) == 0
    assert len(list(iio.imiter(out))) == 4
    assert iio.imread(tmp_path / "r.gif", index=None).shape[:3] == (4, 176, 320)
    assert iio.imread(tmp_path / "s.png").shape[1] > 2 * 320


def test_merge_puts_settings_in_one_table(baseline_eval, tmp_path):
    import eval.evaluate as ev

    write_outputs(baseline_eval, tmp_path / "a")
    write_outputs(baseline_eval, tmp_path / "b")
    assert ev.main(["--merge", str(tmp_path / "a"), str(tmp_path / "b" / "table.json"), "--out", str(tmp_path / "m")]) == 0
    text = (tmp_path / "m" / "table.md").read_text()
    # two evaluations of one setting (say robot none and the iiwa): both blocks, the paper's rows once, after them
    assert text.count("| Expert (oracle) |") == 2 and text.count("SonoRL w/ conf (paper)") == 1
    assert text.rindex("| Expert (oracle) |") < text.index("SonoRL w/ conf (paper)")
    assert len(json.loads((tmp_path / "m" / "table.json").read_text())["tables"]) == 2
    other = json.loads((tmp_path / "a" / "table.json").read_text())
    other["protocol"]["setting"] = "inter" if other["protocol"]["setting"] == "intra" else "intra"
    (tmp_path / "c.json").write_text(json.dumps(other))
    assert ev.main(["--merge", str(tmp_path / "a"), str(tmp_path / "c.json"), str(tmp_path / "b"), "--out", str(tmp_path / "n")]) == 0
    text = (tmp_path / "n" / "table.md").read_text()
    assert text.count("SonoRL w/ conf (paper)") == 2 and text.index(f"| {other['protocol']['setting']} (") > text.rindex(
        f"| {json.loads((tmp_path / 'a' / 'table.json').read_text())['protocol']['setting']} (")


def test_confidence_change_is_reported_when_computed(volumes):
    result = evaluate([(ExpertPolicy(), "expert", "baseline")], volumes=volumes, cases_per_volume=1, max_volumes=1,
                      max_steps=5, progress=False, env_kwargs={"confidence": True})
    c = result.rows[0].summary["confidence_change"]
    assert math.isfinite(c["mean"]) and c["std"] == 0.0
    assert result.rows[0].cases[0].mean_confidence_change is not None
    assert "Mean confidence change Δc per step" in markdown_table(result)


def test_robot_options_reach_the_backend_and_an_unknown_one_is_named(volumes, tmp_path, monkeypatch):
    """``--robot-option probe_contact=face`` builds the evaluation's iiwa with the face
    contact (values read as JSON); an option the backend does not take is refused by name."""
    import eval.evaluate as ev
    from sono_mj.exceptions import ConfigurationError

    assert ev.parse_key_values(["probe_contact=face", "move_time=0.3", "check_reachability=false"], "--robot-option") == {
        "probe_contact": "face", "move_time": 0.3, "check_reachability": False}
    with pytest.raises(SystemExit, match="expected KEY=VALUE"):
        ev.parse_key_values(["probe_contact"], "--robot-option")
    built = []
    real = ev.make_env

    def make(setting, robot, vols, voxel_mm, max_steps, **kw):
        env = real(setting, robot, volumes, voxel_mm, max_steps, **kw)
        built.append(env.unwrapped.backend)
        return env

    monkeypatch.setattr(ev, "make_env", make)
    args = ["--policy", "expert", "--robot", "iiwa", "--cases-per-volume", "1", "--max-volumes", "1", "--max-steps", "2",
            "--out", str(tmp_path), "--no-progress"]
    assert ev.main(args + ["--robot-option", "probe_contact=face"]) == 0
    assert built[-1].probe_contact == "face"
    with pytest.raises(ConfigurationError, match="robot='iiwa' has no option 'probe_contakt'"):
        ev.main(args + ["--robot-option", "probe_contakt=face"])


@pytest.mark.parametrize("press_force", [5.0, 0.0])
def test_the_arms_contact_loss_and_cost_are_summed_over_each_episode(volumes, press_force, monkeypatch):
    """With the iiwa each case carries its steps' settled contact losses, force drop-outs
    (``contact_lost_ms``) and safe-RL cost summed, as the environment's ``info`` reported them
    step by step; the row sums them over its cases and the table says so. With the press taken
    off (0 N) every step ends with contact lost (a blank image, one unit of cost each); at 5 N none."""
    pytest.importorskip("sono_mj.backends.iiwa")
    import eval.evaluate as ev

    infos = []

    def recording_run(env, policy, case, on_step=None):
        def record(env_, obs, info, action):
            if action is not None:
                infos.append(info)
        return real_run(env, policy, case, on_step=record)

    real_run = ev.run_episode
    monkeypatch.setattr(ev, "run_episode", recording_run)
    result = evaluate([(ExpertPolicy(), "expert", "baseline")], robot="iiwa", volumes=volumes[:1], cases_per_volume=1,
                      max_steps=4, progress=False, env_kwargs={"robot_options": {"press_force": press_force}})
    case = result.rows[0].cases[0]
    assert len(infos) == case.steps >= 1
    assert case.extra["contact_lost_steps"] == sum(bool(i["contact_lost"]) for i in infos)
    assert case.extra["contact_lost_ms"] == pytest.approx(sum(i["contact_lost_ms"] for i in infos))
    assert case.extra["cost"] == pytest.approx(sum(i["cost"] for i in infos))
    for term in infos[0]["cost_terms"]:
        assert case.extra[f"cost_{term}"] == pytest.approx(sum(i["cost_terms"][term] for i in infos))
    assert sum(result.rows[0].summary["contact"]["cost_terms"].values()) == pytest.approx(case.extra["cost"])
    summary = result.rows[0].summary["contact"]
    assert (summary["cases"], summary["steps"], summary["contact_lost_steps"]) == (1, case.steps, case.extra["contact_lost_steps"])
    if press_force == 0.0:
        assert case.extra["contact_lost_steps"] == case.steps and case.extra["cost"] >= case.steps
    else:
        assert case.extra["contact_lost_steps"] == 0 and case.extra["cost"] == 0.0
    assert "steps lost" in markdown_table(result)
    no_robot = evaluate([(ExpertPolicy(), "expert", "baseline")], volumes=volumes[:1], cases_per_volume=1, max_steps=2, progress=False)
    assert "contact" not in no_robot.rows[0].summary and "cost" not in no_robot.rows[0].cases[0].extra

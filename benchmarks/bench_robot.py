"""The robot in the loop: wall time per action of ``robot="iiwa"`` beside ``robot="none"``.

``run(quick)`` returns medians over random actions (the paper's 10 actions, random step
levels 1..5 mm / deg, surface tracking, the 30 deg tilt limit) from random starts on the
analytic curved back of the tests (1 mm voxels, 110 x 150 mm):

* ``robot_action_ms_dynamic``: IK + physics move + settle + FK (the default controller);
* ``robot_action_ms_kinematic``: IK + FK only (``robot="iiwa-kinematic"``);
* ``robot_action_ms_none``: the exact backend, same commanded poses;
* ``robot_action_ratio_dynamic_to_none``: the two medians' ratio (same run);
* ``robot_action_cpu_ms_dynamic``: median process CPU time per dynamic action (less
  sensitive than wall time to other jobs on the machine);
* ``robot_reconfigurations``: reconfigurations among the dynamic actions;
* ``robot_action_cpu_ms_none`` and ``robot_action_cpu_ratio_dynamic_to_none``: the same in CPU
  time, and the ratio of the two CPU medians;
* ``env_step_ms_iiwa`` / ``env_step_ms_none`` (wall), ``env_step_cpu_ms_iiwa`` /
  ``env_step_cpu_ms_none`` and ``env_step_cpu_ratio_iiwa_to_none``: a whole environment step
  (task, move, image with the tissue compression, reward) with ``robot="iiwa"`` and with
  ``robot="none"``, the same random actions from the same starts on the analytic phantom,
  medians in one run;
* ``robot_ik_ms_per_target`` and ``robot_ik_iterations``: mink IK alone per commanded pose;
* ``robot_mj_step_us``: one physics step of the scene with the probe in contact;
* ``robot_sim_steps_per_action``: physics steps per dynamic action;
* ``robot_load_s``: scene composition + reachability check of a new volume;
* tracking figures of the dynamic moves (median / max tangential mm, deg, |F - 5 N|).

Timings are single-threaded wall time (``OMP/MKL`` threads do not matter: MuJoCo and
daqp run on one core). ``python -m benchmarks.bench_robot [--quick]`` prints the JSON;
``--cohort N`` instead prints the tracking and force of the arm on the first N volumes of
the cohort's intra test split (1 mm; :func:`cohort_tracking`); ``--contacts N`` the two
contact models of the probe (tip, face) side by side on them (:func:`contact_models`).
"""

from __future__ import annotations

import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np


def _volume():
    from sono_mj.phantom import curved_back
    from sono_mj.surface import extract_surface

    volume = curved_back()
    return volume, extract_surface(volume)


def _commands(volume, surface, rng, count: int):
    """Random starts and action sequences as (start, [commanded, ...]) episodes."""
    from sono_mj.pose import ProbePose
    from sono_mj.task import apply_action

    episodes = []
    per = 20
    for _ in range(max(1, count // per)):
        lo, size = volume.lower, volume.size
        x, y = lo[0] + rng.uniform(0.3, 0.7) * size[0], lo[1] + rng.uniform(0.2, 0.8) * size[1]
        start = ProbePose.upright(np.array([x, y, surface.height(x, y)]), rng.uniform(0, 2 * np.pi))
        pose, seq = start, []
        for _ in range(per):
            level = int(rng.integers(1, 6))
            new, violated = apply_action(pose, int(rng.integers(10)), level * 1e-3, np.deg2rad(level), surface)
            if violated:
                continue
            seq.append(new)
            pose = new
        episodes.append((start, seq))
    return episodes


def _median_ms(times: list[float]) -> float:
    return round(float(np.median(times)) * 1e3, 4)


def _env_steps(episodes: int, steps: int) -> dict:
    """Median wall and CPU time of ``env.step`` with the iiwa and without a robot (same actions,
    same starts) on the analytic phantom with a goal (seed 0, 1 mm)."""
    from sono_mj.env import ProbeNavEnv
    from sono_mj.phantom import make_phantom

    volume = make_phantom(voxel_mm=1.0, seed=0)
    out = {}
    actions = np.random.default_rng(1).integers(0, 10, (episodes, steps))
    for robot in ("iiwa", "none"):
        env = ProbeNavEnv(volumes=[volume], robot=robot, max_steps=steps + 1)
        wall, cpu = [], []
        for e in range(episodes):
            env.reset(seed=e)
            for a in actions[e]:
                t, c = time.perf_counter(), time.process_time()
                _, _, terminated, truncated, _ = env.step(int(a))
                wall.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
                if terminated or truncated:
                    break
        env.close()
        out[f"env_step_ms_{robot}"] = _median_ms(wall)
        out[f"env_step_cpu_ms_{robot}"] = _median_ms(cpu)
    out["env_step_cpu_ratio_iiwa_to_none"] = round(out["env_step_cpu_ms_iiwa"] / max(out["env_step_cpu_ms_none"], 1e-6), 1)
    return out


def run(quick: bool = False) -> dict:
    from sono_mj.backends import make_backend

    volume, surface = _volume()
    rng = np.random.default_rng(0)
    episodes = _commands(volume, surface, rng, 40 if quick else 200)
    out: dict = {}

    t0 = time.perf_counter()
    dynamic = make_backend("iiwa")
    dynamic.load(volume, surface)
    out["robot_load_s"] = round(time.perf_counter() - t0, 3)

    for name in ("iiwa", "iiwa-kinematic", "none"):
        backend = dynamic if name == "iiwa" else make_backend(name)
        if name != "iiwa":
            backend.load(volume, surface)
        times, cpu, tang, deg, force, steps, reconfigured = [], [], [], [], [], [], 0
        for start, seq in episodes:
            backend.reset(start, rng)
            for commanded in seq:
                t_before = backend.data.time if name == "iiwa" else 0.0
                t, c = time.perf_counter(), time.process_time()
                result = backend.move(commanded)
                times.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
                if name == "iiwa":
                    steps.append(round((backend.data.time - t_before) / backend.model.opt.timestep))
                    tang.append(result.info["tangential_error_mm"])
                    deg.append(result.info["tracking_error_deg"])
                    force.append(abs(result.info["contact_force"] - 5.0))
                    reconfigured += bool(result.info.get("reconfigured"))
        key = {"iiwa": "dynamic", "iiwa-kinematic": "kinematic", "none": "none"}[name]
        out[f"robot_action_ms_{key}"] = _median_ms(times)
        out[f"robot_action_cpu_ms_{key}"] = _median_ms(cpu)
        if name == "iiwa":
            out["robot_action_ms_dynamic_p90"] = round(float(np.percentile(times, 90)) * 1e3, 3)
            out["robot_action_cpu_ms_dynamic"] = _median_ms(cpu)
            out["robot_reconfigurations"] = reconfigured
            out["robot_sim_steps_per_action"] = int(np.median(steps))
            out["robot_tangential_error_mm_median"] = round(float(np.median(tang)), 4)
            out["robot_tangential_error_mm_max"] = round(float(np.max(tang)), 4)
            out["robot_orientation_error_deg_max"] = round(float(np.max(deg)), 4)
            out["robot_force_error_n_max"] = round(float(np.max(force)), 4)
            out["robot_actions"] = len(times)

    out["robot_action_ratio_dynamic_to_none"] = round(out["robot_action_ms_dynamic"] / max(out["robot_action_ms_none"], 1e-6), 1)
    out["robot_action_cpu_ratio_dynamic_to_none"] = round(
        out["robot_action_cpu_ms_dynamic"] / max(out["robot_action_cpu_ms_none"], 1e-6), 1)
    out.update(_env_steps(2 if quick else 6, 20))

    # IK alone, from the settled joints of each commanded pose's predecessor
    ik, ctrl = dynamic.ik, dynamic.ctrl
    ik_times, iters = [], []
    for start, seq in episodes:
        dynamic.reset(start, rng)
        q = ctrl.q
        for commanded in seq:
            t = time.perf_counter()
            res = ik.solve(commanded, q, max_iters=dynamic.ik_iterations)
            ik_times.append(time.perf_counter() - t)
            iters.append(res.iterations)
            q = res.q
    out["robot_ik_ms_per_target"] = _median_ms(ik_times)
    out["robot_ik_iterations"] = float(np.median(iters))

    # one contact step
    m, d = dynamic.model, dynamic.data
    n = 500 if quick else 3000
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    out["robot_mj_step_us"] = round((time.perf_counter() - t) / n * 1e6, 2)
    out["robot_timestep_ms"] = m.opt.timestep * 1e3
    for backend in (dynamic,):
        backend.close()
    return out


def cohort_tracking(volumes: int = 3, actions: int = 40) -> list[dict]:
    """Per cohort test volume: random actions (as :func:`run`) from a random start, the worst
    settled tangential error (mm), orientation error (deg) and the contact-force range (N)."""
    from sono_mj.backends import make_backend
    from sono_mj.env import default_volumes
    from sono_mj.surface import extract_surface

    rng = np.random.default_rng(0)
    rows = []
    for volume in default_volumes("intra", "test", voxel_mm=1.0)[:volumes]:
        surface = extract_surface(volume)
        backend = make_backend("iiwa", check_reachability=False)
        backend.load(volume, surface)
        tang, deg, force = [], [], []
        for start, seq in _commands(volume, surface, rng, actions):
            backend.reset(start, rng)
            for commanded in seq:
                info = backend.move(commanded).info
                if info["robot_status"] == "ok":
                    tang.append(info["tangential_error_mm"])
                    deg.append(info["tracking_error_deg"])
                    force.append(info["contact_force"])
        backend.close()
        rows.append({"volume": volume.name, "moves": len(tang), "tangential_mm_max": round(max(tang), 3),
                     "orientation_deg_max": round(max(deg), 3), "force_n": [round(min(force), 2), round(max(force), 2)]})
    return rows


def _tilt_slides(surface, start):
    """Tilting and sliding: 5 deg steps to 30 deg about +-x_P and +-y_P from ``start``, each
    followed by four 4 mm slides along the tilted probe's x_P and y_P (the task's moves)."""
    from sono_mj.pose import ProbePose, rotation_about
    from sono_mj.task import horizontal_direction

    episodes = []
    for axis in "xy":
        for sign in (1.0, -1.0):
            pose, seq = start, []
            for _ in range(6):
                pose = ProbePose(pose.position, pose.rotation @ rotation_about(axis, sign * np.deg2rad(5.0)))
                seq.append(pose)
            for k in range(4):
                p = pose.position + 4e-3 * horizontal_direction(pose.x_axis if k % 2 == 0 else pose.y_axis)
                p[2] = surface.height(p[0], p[1])
                pose = ProbePose(p, pose.rotation)
                seq.append(pose)
            episodes.append((start, seq))
    return episodes


def contact_models(volumes: int = 3, actions: int = 40) -> dict:
    """The probe's two contact models (``probe_contact="tip"`` and ``"face"``) in one run, on the
    first ``volumes`` volumes of the cohort's intra test split (1 mm): per volume ``actions``
    random actions (as :func:`run`) from random starts and the tilt-and-slide sequences of
    :func:`_tilt_slides` from the first start; each episode runs with the tip, then the face
    (interleaved, so both see the same machine load). Per model over the moves that are
    ``"ok"``: settled tangential error (mm) and orientation error (deg), median and max; the
    settled contact force range (N); the face centre's normal offset from the skin (mm, range);
    contact loss during the moves (``contact_lost_ms``: moves with any, the longest, the sum)
    and settled contact loss (``contact_lost`` events); the median CPU time per move (ms) and
    the face's ratio to the tip; the moves the face re-aimed. The moves of the tilt sequences are reported separately too."""
    from sono_mj.backends import make_backend
    from sono_mj.env import default_volumes
    from sono_mj.surface import extract_surface

    rng = np.random.default_rng(0)
    models = ("tip", "face")
    rec = {m: {k: [] for k in ("tang", "deg", "force", "normal", "lost", "cpu", "event", "tilt", "status", "reaims")} for m in models}
    for volume in default_volumes("intra", "test", voxel_mm=1.0)[:volumes]:
        surface = extract_surface(volume)
        backends = {m: make_backend("iiwa", check_reachability=False, probe_contact=m) for m in models}
        for b in backends.values():
            b.load(volume, surface)
        randoms = _commands(volume, surface, rng, actions)
        episodes = [(e, False) for e in randoms] + [(e, True) for e in _tilt_slides(surface, randoms[0][0])]
        for (start, seq), tilted in episodes:
            for m in models:
                backend, r = backends[m], rec[m]
                backend.reset(start, np.random.default_rng(1))
                for commanded in seq:
                    c = time.process_time()
                    info = backend.move(commanded).info
                    r["cpu"].append(time.process_time() - c)
                    r["status"].append(info["robot_status"])
                    r["reaims"].append(info.get("reaims", 0))
                    if info["robot_status"] != "ok":
                        continue
                    r["tang"].append(info["tangential_error_mm"])
                    r["deg"].append(info["tracking_error_deg"])
                    r["force"].append(info["contact_force"])
                    r["normal"].append(info["normal_offset_mm"])
                    r["lost"].append(info["contact_lost_ms"])
                    r["event"].append(info["contact_lost"])
                    r["tilt"].append(tilted)
        for b in backends.values():
            b.close()
    out: dict = {}
    for m in models:
        r = {k: np.asarray(v) for k, v in rec[m].items()}
        row = {"moves": int(len(r["status"])), "ok": int((r["status"] == "ok").sum()),
               "cpu_ms_median": _median_ms(list(r["cpu"])), "reaimed_moves": int((r["reaims"] > 0).sum())}
        for label, sel in (("all", np.ones(len(r["tang"]), bool)), ("tilt_slide", r["tilt"])):
            row[label] = {
                "moves": int(sel.sum()),
                "tangential_mm": [round(float(np.median(r["tang"][sel])), 3), round(float(r["tang"][sel].max()), 3)],
                "orientation_deg": [round(float(np.median(r["deg"][sel])), 3), round(float(r["deg"][sel].max()), 3)],
                "force_n": [round(float(r["force"][sel].min()), 2), round(float(r["force"][sel].max()), 2)],
                "normal_offset_mm": [round(float(r["normal"][sel].min()), 2), round(float(r["normal"][sel].max()), 2)],
                "moves_with_contact_loss": int((r["lost"][sel] > 0).sum()),
                "contact_lost_ms_max": round(float(r["lost"][sel].max()), 1),
                "contact_lost_ms_sum": round(float(r["lost"][sel].sum()), 1),
                "settled_contact_lost": int(r["event"][sel].sum()),
            }
        out[m] = row
    out["cpu_ratio_face_to_tip"] = round(out["face"]["cpu_ms_median"] / max(out["tip"]["cpu_ms_median"], 1e-9), 2)
    return out


if __name__ == "__main__":
    args = sys.argv[1:]
    if "--contacts" in args:
        print(json.dumps(contact_models(int(args[args.index("--contacts") + 1])), indent=2))
    elif "--cohort" in args:
        print(json.dumps(cohort_tracking(int(args[args.index("--cohort") + 1])), indent=2))
    else:
        print(json.dumps(run(quick="--quick" in args), indent=2))

"""Sweeps of ``python -m train.dqn`` on Ray Tune: Table I and its ablations.

    python -m train.sweep train/sweeps/table1.toml [--address auto|ray://HOST:PORT] [--out DIR]

A spec (TOML, or YAML with PyYAML installed) names the grid::

    name = "table1-quick"
    [trainer]               # flags of python -m train.dqn given to every trial (Config field names)
    preset = "quick"
    robot = "iiwa"
    [grid]                  # every combination is one trial
    setting = ["intra", "inter"]
    conf = [false, true]
    seed = [0, 1, 2]
    [resources]             # per trial (Ray logical resources)
    cpu = 2
    gpu = 0                 # a fraction (0.25) shares one GPU between trials
    [evaluation]            # eval.evaluate on the test split of the trial's setting
    robot = "iiwa"          # default: the trial's own robot
    max_volumes = 0         # 0: every test volume (24 cases)
    volumes = []            # files instead of the cohort's test split
    [failure]
    max_failures = 2        # Ray Tune restarts a dead trial this often within one sweep

Each trial is one Ray Tune trial whose function runs the existing trainer, ``python -m
train.dqn``, in a child process (its own interpreter: the trainer's SIGINT/SIGTERM
checkpointing works, and the child dies with its Ray worker through ``PR_SET_PDEATHSIG``)
in its own run directory ``<out>/trials/<name>/``, with ``--threads`` set to the trial's
CPUs and the GPU Ray assigned (``CUDA_VISIBLE_DEVICES``). A trial whose run directory
already holds a checkpoint is started with the trainer's ``--resume``: a trial Tune
restarts after its worker died, and a trial of a sweep started again, continue from
their last checkpoint. A trial whose evaluation exists is skipped (no Ray work at all).

After training the same child runs ``python -m eval.evaluate``'s ``main`` on the setting's
test split (the protocol of Table I: 3 seeded starts per volume, test-time termination)
and writes ``<run>/eval/table.json``. When every trial is done the sweep writes beside the
trials ``table1.md`` / ``table1.json``: per combination of the grid without ``seed``, the
mean and sample standard deviation over the seeds of each seed's figures (success rate;
mean final position and orientation errors, pose improvement per step, SSIM, steps over
its cases), and ``trials.md`` (every trial's row, eval.evaluate's merged layout).
"""

from __future__ import annotations

import argparse
import ctypes
import itertools
import json
import math
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Sequence

from sono_mj.exceptions import ConfigurationError

#: The package root (the directory holding ``train/``): the children run from here.
ROOT = Path(__file__).resolve().parents[1]
#: Trainer options the sweep owns (one run directory per trial; resuming is its decision).
RESERVED = ("run_dir", "resume")
#: Table sections of a spec and their keys.
SECTIONS = {"name": None, "out": None, "trainer": None, "grid": None,
            "resources": ("cpu", "gpu"), "evaluation": ("robot", "max_volumes", "volumes", "device"),
            "failure": ("max_failures",)}
EVAL_FILE = Path("eval") / "table.json"
#: Per-seed figures of Table I: (column, key of an eval.evaluate row summary, scale).
FIGURES = (("success %", "success_rate", 100.0), ("Δd+Δθ", "pose_improvement", 1.0),
           ("position mm", "position_error_mm", 1.0), ("orientation deg", "orientation_error_deg", 1.0),
           ("SSIM", "ssim", 1.0), ("steps", "steps", 1.0))


# ====================================================================== the spec
@dataclass(frozen=True)
class Trial:
    """One run of the trainer: its name (the grid values), its grid values and every flag."""

    name: str
    params: dict[str, Any]
    flags: dict[str, Any]

    def group(self) -> tuple[tuple[str, Any], ...]:
        """The Table I row the trial belongs to: its grid values without the seed."""
        return tuple((k, v) for k, v in self.params.items() if k != "seed")


@dataclass
class SweepSpec:
    """A parsed spec file (see the module docstring)."""

    path: Path
    name: str
    out: Path
    trainer: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    cpu: float = 1.0
    gpu: float = 0.0
    eval_robot: str | None = None
    eval_max_volumes: int = 0
    eval_volumes: list[str] = field(default_factory=list)
    eval_device: str = "cpu"
    max_failures: int = 2


def _read_mapping(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigurationError(f"{path}: no such sweep spec")
    text = path.read_text()
    try:
        if path.suffix in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError as err:
                raise ConfigurationError(f"{path}: YAML specs need PyYAML (pip install -e '.[distributed]'); or write TOML") from err
            data = yaml.safe_load(text)
        elif path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            raise ConfigurationError(f"{path}: a sweep spec is .toml, .yaml or .yml, not {path.suffix or 'no suffix'}")
    except ConfigurationError:
        raise
    except Exception as err:  # the parsers' own errors name line and column
        raise ConfigurationError(f"{path}: not valid {path.suffix[1:].upper()}: {err}") from err
    if not isinstance(data, dict):
        raise ConfigurationError(f"{path}: a sweep spec is a mapping of sections, got {type(data).__name__}")
    return data


def load_spec(path: str | Path, out: str | Path | None = None) -> SweepSpec:
    """Parse and check a spec: unknown sections and keys, trainer options that
    ``train.dqn`` does not have, the options the sweep owns, and empty grid axes are
    :class:`~sono_mj.exceptions.ConfigurationError` naming the file and the key."""
    from train.dqn import Config

    path = Path(path)
    data = _read_mapping(path)
    for key, value in data.items():
        if key not in SECTIONS:
            raise ConfigurationError(f"{path}: unknown section or key {key!r} (known: {', '.join(SECTIONS)})")
        allowed = SECTIONS[key]
        if allowed is not None:
            if not isinstance(value, dict):
                raise ConfigurationError(f"{path}: [{key}] must be a table")
            for sub in value:
                if sub not in allowed:
                    raise ConfigurationError(f"{path}: unknown key {key}.{sub} (known: {', '.join(allowed)})")
    name = str(data.get("name") or path.stem)
    if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ConfigurationError(f"{path}: name {name!r} may hold only letters, digits, '.', '_' and '-'")
    known = {f.name for f in fields(Config)}
    trainer = dict(data.get("trainer") or {})
    grid = dict(data.get("grid") or {})
    for section, table in (("trainer", trainer), ("grid", grid)):
        if not isinstance(table, dict):
            raise ConfigurationError(f"{path}: [{section}] must be a table of train.dqn options")
        for key in table:
            if key in RESERVED:
                raise ConfigurationError(f"{path}: {section}.{key}: the sweep sets it (one run directory per trial, --resume when a checkpoint exists)")
            if key not in known:
                raise ConfigurationError(f"{path}: {section}.{key} is not an option of python -m train.dqn")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigurationError(f"{path}: grid.{key} must be a non-empty list of values, got {values!r}")
        if key in trainer:
            raise ConfigurationError(f"{path}: {key} is in both [trainer] and [grid]")
    resources = data.get("resources") or {}
    evaluation = data.get("evaluation") or {}
    failure = data.get("failure") or {}
    spec = SweepSpec(
        path=path, name=name, out=Path(out or data.get("out") or Path("runs") / "sweeps" / name).resolve(),
        trainer=trainer, grid=grid, cpu=float(resources.get("cpu", 1)), gpu=float(resources.get("gpu", 0)),
        eval_robot=evaluation.get("robot"), eval_max_volumes=int(evaluation.get("max_volumes", 0)),
        eval_volumes=[str(Path(v).resolve()) for v in evaluation.get("volumes", [])],
        eval_device=str(evaluation.get("device", "cpu")), max_failures=int(failure.get("max_failures", 2)),
    )
    if spec.cpu <= 0 or spec.gpu < 0:
        raise ConfigurationError(f"{path}: resources.cpu must be > 0 and resources.gpu >= 0, got cpu {spec.cpu}, gpu {spec.gpu}")
    if spec.max_failures < 0:
        raise ConfigurationError(f"{path}: failure.max_failures must be >= 0, got {spec.max_failures}")
    for trial in expand_trials(spec):  # every trial's flags through the trainer's own parser
        check_trainer_flags(spec, trial)
    return spec


def _slug(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) else value
    return re.sub(r"[^A-Za-z0-9.]+", "", text.lower()) or "x"


def expand_trials(spec: SweepSpec) -> list[Trial]:
    """The cartesian product of the grid (axes in the spec's order), each trial named
    ``key-value_key-value...``; with no grid, one trial named ``run``."""
    keys = list(spec.grid)
    trials = []
    for combo in itertools.product(*(spec.grid[k] for k in keys)):
        params = dict(zip(keys, combo))
        name = "_".join(f"{k.replace('_', '')}-{_slug(v)}" for k, v in params.items()) or "run"
        trials.append(Trial(name, params, {**spec.trainer, **params}))
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        raise ConfigurationError(f"{spec.path}: grid values give equal trial names ({names}); make them distinct")
    return trials


def flags_to_argv(flags: dict[str, Any]) -> list[str]:
    """``train.dqn`` command-line arguments of ``{option: value}``: ``True`` -> ``--name``,
    ``False`` -> ``--no-name``, a list -> ``--name v1 v2``, else ``--name value``."""
    argv: list[str] = []
    for key, value in flags.items():
        name = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            argv.append(name if value else "--no-" + key.replace("_", "-"))
        elif isinstance(value, (list, tuple)):
            argv += [name, *map(str, value)]
        elif value is None:
            continue
        else:
            argv += [name, str(value)]
    return argv


def trainer_argv(spec: SweepSpec, trial: Trial, run_dir: Path) -> list[str]:
    """The trainer's arguments for ``trial``: its flags, its run directory and the
    sweep's defaults where the spec says nothing: ``--threads`` = the trial's CPUs, no
    progress bars, no test evaluation inside the trainer (the sweep runs eval.evaluate)."""
    flags = dict(trial.flags)
    flags.setdefault("threads", max(1, int(spec.cpu)))
    flags.setdefault("progress", False)
    flags.setdefault("test_eval", False)
    return flags_to_argv(flags) + ["--run-dir", str(run_dir)]


def check_trainer_flags(spec: SweepSpec, trial: Trial) -> None:
    """Parse a trial's arguments with ``train.dqn``'s own parser (bad values fail here,
    before any Ray work)."""
    from train.dqn import build_parser, resolve_config

    argv = trainer_argv(spec, trial, spec.out / "trials" / trial.name)
    parser = build_parser()
    parser.exit_on_error = False
    try:
        args = vars(parser.parse_args(argv))
        resolve_config(args)
    except (argparse.ArgumentError, TypeError, ValueError, KeyError) as err:
        raise ConfigurationError(f"{spec.path}: trial {trial.name}: python -m train.dqn rejects {' '.join(argv)}: {err}") from err
    except SystemExit as err:  # argparse reports some errors by exiting even with exit_on_error False
        raise ConfigurationError(f"{spec.path}: trial {trial.name}: python -m train.dqn rejects {' '.join(argv)}") from err


# ====================================================================== one trial
def trial_dir(spec: SweepSpec, trial: Trial) -> Path:
    return spec.out / "trials" / trial.name


def trial_finished(run_dir: Path) -> bool:
    """Trained to the end and evaluated (what a restarted sweep skips)."""
    return (run_dir / EVAL_FILE).is_file() and _trained(run_dir)


def _trained(run_dir: Path) -> bool:
    try:
        return not json.loads((run_dir / "summary.json").read_text())["stopped_early"]
    except (FileNotFoundError, KeyError, json.JSONDecodeError):
        return False


def evaluation_argv(spec_eval: dict[str, Any], run_dir: Path, label: str) -> list[str]:
    """``eval.evaluate`` arguments for the trained network of ``run_dir`` on the test split
    of its setting (robot, voxel size, step limit from its ``config.json``)."""
    cfg = json.loads((run_dir / "config.json").read_text())
    argv = ["--checkpoint", f"{label}={run_dir}", "--no-baselines", "--no-progress", "--out", str(run_dir / "eval"),
            "--setting", cfg["setting"], "--robot", spec_eval.get("robot") or cfg["robot"], "--voxel-mm", str(cfg["voxel_mm"]),
            "--max-steps", str(cfg["max_steps"]), "--device", spec_eval.get("device", "cpu"),
            "--threads", str(max(1, int(cfg.get("threads") or 1)))]
    if spec_eval.get("volumes"):
        argv += ["--volumes", *spec_eval["volumes"]]
    if spec_eval.get("max_volumes"):
        argv += ["--max-volumes", str(spec_eval["max_volumes"])]
    return argv


def child_main(job_file: str | Path) -> int:
    """The trial's child process: ``train.dqn.main`` (unless the run is already trained),
    then ``eval.evaluate.main`` on the test split."""
    job = json.loads(Path(job_file).read_text())
    run_dir = Path(job["run_dir"])
    if job["train"]:
        from train.dqn import main as train_main

        rc = train_main(job["trainer_argv"])
        if rc != 0:
            return rc
    from eval.evaluate import main as eval_main

    return eval_main(evaluation_argv(job["evaluation"], run_dir, job["name"]))


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the Ray worker that started it dies (the
    trainer then checkpoints and exits), so that a killed trial leaves no orphan."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the child may outlive a killed worker
        pass


def checkpoint_progress(run_dir: Path) -> dict[str, Any]:
    """``phase`` and ``step`` of the run's latest checkpoint (its name), for Tune's table."""
    try:
        name = (run_dir / "checkpoints" / "latest").read_text().strip()
    except FileNotFoundError:
        return {"phase": "starting", "step": 0}
    phase, _, step = name.rpartition("_")
    return {"phase": {"step": "rl"}.get(phase, phase), "step": int(step) if step.isdigit() else 0}


def read_attempts(run_dir: Path) -> list[dict[str, Any]]:
    """The starts of a trial (``trial.json``): worker and child pid, what it resumed from."""
    try:
        return json.loads((run_dir / "trial.json").read_text())["attempts"]
    except FileNotFoundError:
        return []


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` of this machine still runs (a zombie does not)."""
    try:
        with open(f"/proc/{int(pid)}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the kernel
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return False
        return True


def wait_for_previous_child(attempts: list[dict[str, Any]], timeout_s: float = 300.0) -> None:
    """A restarted trial waits until the child of its previous start on this machine has
    exited (after its worker died it is still writing its SIGTERM checkpoint)."""
    if not attempts or attempts[-1].get("host") != socket.gethostname() or not attempts[-1].get("child_pid"):
        return
    deadline = time.monotonic() + timeout_s
    while process_alive(attempts[-1]["child_pid"]) and time.monotonic() < deadline:
        time.sleep(0.2)


def _write_attempts(run_dir: Path, attempts: list[dict[str, Any]]) -> None:
    from train.checkpoint import atomic_write_bytes

    atomic_write_bytes(run_dir / "trial.json", json.dumps({"attempts": attempts}, indent=2).encode())


def trial_function(config: dict[str, Any]) -> None:
    """The Ray Tune trainable: start the child, report its checkpoint progress every few
    seconds, fail the trial (for Tune to restart) when the child fails."""
    from ray import tune

    from train.checkpoint import latest_checkpoint

    job = dict(config["job"])
    run_dir = Path(job["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    attempts = read_attempts(run_dir)
    wait_for_previous_child(attempts)
    ckpt = latest_checkpoint(run_dir)
    job["train"] = not _trained(run_dir)
    if job["train"] and ckpt is not None:
        job["trainer_argv"] = [*job["trainer_argv"], "--resume"]
    job_file = run_dir / "trial_job.json"
    job_file.write_text(json.dumps(job, indent=2))
    attempts.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "host": socket.gethostname(), "worker_pid": os.getpid(), "child_pid": None,
                     "resumed_from": ckpt.name if job["train"] and ckpt is not None else None, "train": job["train"]})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    with open(run_dir / "trial.log", "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "train.sweep", "--child", str(job_file)], stdout=log,
                                stderr=subprocess.STDOUT, cwd=str(ROOT), env=env, preexec_fn=_die_with_parent)
    attempts[-1]["child_pid"] = proc.pid
    _write_attempts(run_dir, attempts)
    try:
        while proc.poll() is None:
            time.sleep(float(config.get("poll_s", 2.0)))
            tune.report({**checkpoint_progress(run_dir), "attempt": len(attempts)})
    finally:
        if proc.poll() is None:  # the trial was stopped: let the trainer checkpoint
            proc.send_signal(signal.SIGTERM)
            proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"trial {job['name']}: the child exited with {proc.returncode}; see {run_dir / 'trial.log'}")
    tune.report({**checkpoint_progress(run_dir), "attempt": len(attempts), "done": True})


# ====================================================================== the sweep
@dataclass
class SweepOutcome:
    """What a call of :func:`run_sweep` did."""

    out: Path
    skipped: list[str]
    finished: list[str]
    failed: list[str]
    table: Path | None


def run_sweep(spec: SweepSpec, address: str | None = None, num_cpus: int | None = None, verbose: int = 1,
              poll_s: float = 2.0) -> SweepOutcome:
    """Run every unfinished trial of ``spec`` on Ray Tune, then write the merged tables."""
    trials = expand_trials(spec)
    (spec.out / "trials").mkdir(parents=True, exist_ok=True)
    spec_record = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(spec).items()}
    (spec.out / "sweep.json").write_text(json.dumps({"spec": spec_record, "trials": [t.name for t in trials]}, indent=2))
    skipped = [t.name for t in trials if trial_finished(trial_dir(spec, t))]
    pending = [t for t in trials if t.name not in skipped]
    for name in skipped:
        print(f"sweep {spec.name}: {name} finished earlier, skipped", file=sys.stderr)
    evaluation = {"robot": spec.eval_robot, "max_volumes": spec.eval_max_volumes, "volumes": spec.eval_volumes,
                  "device": spec.eval_device}
    if pending:
        from ray import tune

        from train.distributed import connect

        started = connect(address, num_cpus)
        try:
            jobs = [{"name": t.name, "run_dir": str(trial_dir(spec, t)), "evaluation": evaluation,
                     "trainer_argv": trainer_argv(spec, t, trial_dir(spec, t))} for t in pending]
            resources = {"cpu": spec.cpu, "gpu": spec.gpu}
            tuner = tune.Tuner(
                tune.with_resources(trial_function, resources),
                param_space={"job": tune.grid_search(jobs), "poll_s": poll_s},
                tune_config=tune.TuneConfig(trial_name_creator=lambda t: t.config["job"]["name"],
                                            trial_dirname_creator=lambda t: t.config["job"]["name"]),
                run_config=tune.RunConfig(name=f"tune-{time.strftime('%Y%m%d-%H%M%S')}", storage_path=str(spec.out / "tune"),
                                          failure_config=tune.FailureConfig(max_failures=spec.max_failures), verbose=verbose),
            )
            tuner.fit()
        finally:
            if started:
                import ray

                ray.shutdown()
    finished = [t.name for t in pending if trial_finished(trial_dir(spec, t))]
    failed = [t.name for t in pending if t.name not in finished]
    table = write_tables(spec, trials) if not failed else None
    return SweepOutcome(spec.out, skipped, finished, failed, table)


# ====================================================================== the tables
def seed_statistics(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1; NaN for one seed)."""
    vals = [float(v) for v in values]
    return statistics.fmean(vals), statistics.stdev(vals) if len(vals) > 1 else math.nan


def trial_figures(run_dir: Path) -> dict[str, float]:
    """One seed's figures: the trained network's row of its eval.evaluate table."""
    table = json.loads((run_dir / EVAL_FILE).read_text())
    summary = table["rows"][0]["summary"]
    out = {"cases": summary["cases"]}
    for _, key, _ in FIGURES:
        value = summary[key]
        out[key] = float(value["mean"] if isinstance(value, dict) else value)
    return out


def table_one(spec: SweepSpec, trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """Rows of the merged Table I: per grid combination without the seed, every figure's
    mean and sample standard deviation over the seeds."""
    groups: dict[tuple, list[Trial]] = {}
    for trial in trials:
        groups.setdefault(trial.group(), []).append(trial)
    rows = []
    for group, members in groups.items():
        per_seed = [trial_figures(trial_dir(spec, t)) for t in members]
        row: dict[str, Any] = {"params": dict(group), "trials": [t.name for t in members],
                               "seeds": [t.flags.get("seed", 0) for t in members], "cases": [f["cases"] for f in per_seed]}
        for _, key, scale in FIGURES:
            mean, std = seed_statistics([f[key] * scale for f in per_seed])
            row[key] = {"mean": mean, "std": std, "per_seed": [f[key] * scale for f in per_seed]}
        rows.append(row)
    return rows


def _cell(stat: dict[str, float]) -> str:
    std = "--" if math.isnan(stat["std"]) else f"{stat['std']:.2f}"
    return f"{stat['mean']:.2f} ± {std}"


def write_tables(spec: SweepSpec, trials: Sequence[Trial]) -> Path:
    """``table1.md`` / ``table1.json`` (mean ± std over seeds) and ``trials.md`` (every
    trial, eval.evaluate's merged layout) in the sweep directory; returns ``table1.md``."""
    from eval.evaluate import merged_table

    rows = table_one(spec, trials)
    keys = [k for k in spec.grid if k != "seed"]
    lines = [f"# Table I: sweep {spec.name}", "",
             f"Test split of each setting by eval.evaluate's protocol; every figure: mean ± sample standard "
             f"deviation over the seeds of each seed's mean over its cases. Spec: {spec.path.name}; "
             f"trainer flags of every trial: {' '.join(flags_to_argv(spec.trainer)) or '(defaults)'}.", "",
             "| " + " | ".join([*keys, "seeds", *(c for c, _, _ in FIGURES)]) + " |",
             "|" + " --- |" * (len(keys) + 1 + len(FIGURES))]
    for row in rows:
        cells = [json.dumps(row["params"][k]) if not isinstance(row["params"][k], str) else row["params"][k] for k in keys]
        cells.append(f"{len(row['seeds'])} ({row['cases'][0]} cases each)")
        cells += [_cell(row[key]) for _, key, _ in FIGURES]
        lines.append("| " + " | ".join(cells) + " |")
    md = spec.out / "table1.md"
    md.write_text("\n".join(lines) + "\n")
    (spec.out / "table1.json").write_text(json.dumps({"sweep": spec.name, "rows": rows}, indent=2) + "\n")
    tables = [json.loads((trial_dir(spec, t) / EVAL_FILE).read_text()) for t in trials]
    (spec.out / "trials.md").write_text(merged_table(tables, paper_reference=False))
    return md


# ====================================================================== command line
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m train.sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("spec", nargs="?", help="sweep spec (.toml, .yaml)")
    parser.add_argument("--address", default=None, help="an existing Ray cluster: 'auto' or ray://HOST:PORT (default: a local one)")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local cluster (default: all)")
    parser.add_argument("--out", default=None, help="sweep directory (default: the spec's out, else runs/sweeps/<name>)")
    parser.add_argument("--list", action="store_true", help="print the trials and their commands, run nothing")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.child:
        from sono_mj.backends import use_headless_gl

        use_headless_gl()
        return child_main(args.child)
    if not args.spec:
        build_parser().error("give a sweep spec")
    spec = load_spec(args.spec, args.out)
    if args.list:
        for t in expand_trials(spec):
            print(f"{t.name}: python -m train.dqn {' '.join(trainer_argv(spec, t, trial_dir(spec, t)))}")
        return 0
    outcome = run_sweep(spec, address=args.address, num_cpus=args.num_cpus)
    print(f"sweep {spec.name} in {outcome.out}: {len(outcome.finished)} trials finished now, {len(outcome.skipped)} earlier, "
          f"{len(outcome.failed)} failed{': ' + ', '.join(outcome.failed) if outcome.failed else ''}", file=sys.stderr)
    if outcome.table is not None:
        print(outcome.table.read_text())
        print(f"wrote {outcome.table}, {outcome.out / 'table1.json'} and {outcome.out / 'trials.md'}", file=sys.stderr)
    return 1 if outcome.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Closed-loop benchmark runner behind ``scripts/benchmark``.

For each seed it starts the sim bridge, the tracker and the recorder as real ROS node
processes (``ros2 run``) on a private DDS domain, flies the selected episodes of a suite
through them, waits for the bridge to finish, stops the recorder cleanly and scores the
bags with the bag evaluator. Episodes that already have a complete recording in ``--out``
are skipped, so an interrupted run resumes where it stopped.

    DIR/seed-<s>/bags/     recorder output (one folder of segments per episode)
    DIR/seed-<s>/logs/     each node's log
    (with --workers N: bags/worker-<i>/ and logs/worker-<i>/, one node graph per worker)
    DIR/report.json        DESIGN.md's report schema, pooled over seeds
    DIR/report.csv, DIR/report.md, DIR/plots/

``--workers N`` splits each seed's episodes over N node graphs running at once, each on its
own DDS domain: as threads of this process by default, or as Ray tasks with ``--ray local``
(``ray.init(num_cpus=N)``) or ``--ray ADDRESS`` (an existing cluster; every node needs this
workspace at the same path). A worker that fails loses only its own episodes, which a rerun
flies again.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

POLICIES = ("cosfly-vla", "openvla-style", "servo", "pursuit", "expert")
END_STATES = {1: "DONE", 2: "COLLISION", 3: "ABORTED"}

EPILOG = """\
examples:
  scripts/benchmark --suite seen-test --policy expert --episodes 5 --out runs/expert
  scripts/benchmark --suite unseen-test --policy servo --difficulty Hard --out runs/servo-hard
  scripts/benchmark --suite seen-test --policy cosfly-vla --seeds 0 1 2 --mode free --out runs/vla
"""


@dataclass
class Run:
    seed: int
    episode_ids: list[str]
    root: Path
    shard: str = ""  # "worker-<i>" when the seed's episodes are split over workers
    domain: str = ""  # ROS_DOMAIN_ID; "" = derived from this process and the seed

    @property
    def bags(self) -> Path:
        return self.root / "bags" / self.shard  # Path / "" is the path itself

    @property
    def logs(self) -> Path:
        return self.root / "logs" / self.shard

    def shards(self, workers: int) -> list[Run]:
        """This run's episodes dealt round-robin over ``workers`` runs on distinct domains."""
        if workers <= 1 or len(self.episode_ids) <= 1:
            return [self]
        base = int(_domain_id(self.seed)) - 1
        return [
            Run(
                self.seed,
                self.episode_ids[i::workers],
                self.root,
                f"worker-{i}",
                str(1 + (base + i) % 200),
            )  # fmt: skip
            for i in range(min(workers, len(self.episode_ids)))
        ]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="scripts/benchmark",
        description="Fly suite episodes through the real ROS graph (sim bridge, tracker, "
        "recorder), record every episode to rosbag2 and score the bags (report.json, CSV, "
        "Markdown tables, plots).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--suite", required=True, help="suite name (seen-test, unseen-test, ...) or JSON file"
    )
    p.add_argument(
        "--policy",
        default="cosfly-vla",
        choices=POLICIES,
        help="tracker policy (default cosfly-vla)",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=0,
        metavar="N",
        help="the first N selected episodes (default: all)",
    )
    p.add_argument(
        "--episode-ids", default="", metavar="IDS", help="comma-separated episode ids instead"
    )
    p.add_argument(
        "--difficulty",
        default="",
        metavar="GRADES",
        help="only these grades, e.g. Hard or Easy,Medium",
    )
    p.add_argument(
        "--out", required=True, type=Path, metavar="DIR", help="output folder (resumable)"
    )
    p.add_argument(
        "--seeds", type=int, nargs="+", default=[0], help="policy seeds; one run each (default 0)"
    )
    p.add_argument(
        "--mode",
        default="lockstep",
        choices=("lockstep", "free"),
        help="bridge mode (default lockstep)",
    )
    p.add_argument(
        "--realtime-factor", type=float, default=1.0, help="free mode: sim s per wall s (default 1)"
    )
    p.add_argument(
        "--history-source",
        default="truth",
        choices=("truth", "predicted"),
        help="tracker history protocol",
    )
    p.add_argument("--checkpoint", default="", help="policy checkpoint (default: the shipped one)")
    p.add_argument(
        "--storage", default="mcap", choices=("mcap", "sqlite3"), help="bag storage (default mcap)"
    )
    p.add_argument(
        "--image-format",
        default="raw",
        choices=("raw", "jpeg"),
        help="camera in bags (default raw)",
    )
    p.add_argument(
        "--episode-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="wall seconds allowed per episode",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the per-episode plots")
    p.add_argument(
        "--workers", type=int, default=1, metavar="N",
        help="node graphs flying episodes at once (default 1; each needs about one core)",
    )  # fmt: skip
    p.add_argument(
        "--ray", default="off", metavar="off|local|ADDRESS",
        help="run the workers as Ray tasks: local = ray.init(num_cpus=N), or a cluster "
        "address such as auto or ray://host:10001 (default off: threads of this process)",
    )  # fmt: skip
    return p


def select_episodes(args: argparse.Namespace) -> list[str]:
    from cosfly_sim.suites import load_suite

    suite = load_suite(args.suite)
    episodes = suite.episodes
    if args.episode_ids:
        wanted = [e.strip() for e in args.episode_ids.split(",") if e.strip()]
        known = {e.episode_id for e in episodes}
        unknown = [e for e in wanted if e not in known]
        if unknown:
            raise SystemExit(
                f"scripts/benchmark: unknown episode id(s) in {args.suite}: {', '.join(unknown)}"
            )
        return wanted
    if args.difficulty:
        grades = {g.strip().lower() for g in args.difficulty.split(",")}
        episodes = [e for e in episodes if e.difficulty.lower() in grades]
    ids = [e.episode_id for e in episodes]
    if args.episodes:
        ids = ids[: args.episodes]
    if not ids:
        raise SystemExit(f"scripts/benchmark: no episodes selected from {args.suite}")
    return ids


def recorded_episodes(bags: Path) -> set[str]:
    """Episodes with a complete, scorable recording (they are skipped on resume)."""
    if not bags.exists():
        return set()
    from cosfly_eval.evaluator import evaluate_bags

    evaluation = evaluate_bags([bags], skip_images=True, progress=False)
    return {r.episode_id for r in evaluation.results if r.valid}


def _domain_id(seed: int) -> str:
    return str(1 + (os.getpid() * 7 + seed) % 200)


def _start(cmd: list[str], log_path: Path, env: dict[str, str]) -> subprocess.Popen:
    log = open(log_path, "wb")
    return subprocess.Popen(
        cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
    )


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    except ProcessLookupError:
        pass


def _ros_args(params: dict) -> list[str]:
    out = ["--ros-args"]
    for key, value in params.items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        out += ["-p", f"{key}:={value}"]
    return out


class StatusWatcher:
    """Counts finished episodes from /cosfly/episode/status for the progress bar."""

    def __init__(self, domain: str):
        import rclpy
        from cosfly_sim.topics import TOPIC_STATUS
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from cosfly_msgs.msg import EpisodeStatus

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(domain))
        self.node = rclpy.create_node("cosfly_benchmark_watch", context=self.context)
        self.finished: dict[str, str] = {}
        self.current = ""
        self.node.create_subscription(
            EpisodeStatus,
            TOPIC_STATUS,
            self._on_status,
            QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE),
        )
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # the context shut down under us
                return

    def _on_status(self, msg) -> None:
        self.current = msg.episode_id
        if msg.state in END_STATES:
            self.finished[msg.episode_id] = END_STATES[msg.state]

    def close(self) -> None:
        import rclpy

        rclpy.shutdown(context=self.context)
        self.thread.join(timeout=2)


def fly(run: Run, args: argparse.Namespace, bar: tqdm, on_tick: Callable | None = None) -> int:
    """Fly ``run.episode_ids`` through the bridge, tracker and recorder processes; returns
    how many of them finished.

    ``on_tick(processes, finished)``, if given, is called twice a second with the node
    processes by name and the ids of the episodes finished so far (the soak benchmark
    samples their memory)."""
    run.logs.mkdir(parents=True, exist_ok=True)
    run.bags.mkdir(parents=True, exist_ok=True)
    domain = run.domain or _domain_id(run.seed)
    env = dict(os.environ, ROS_DOMAIN_ID=domain, PYTHONUNBUFFERED="1")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    recorder = _start(
        ["ros2", "run", "cosfly_eval", "recorder"]
        + _ros_args(
            {
                "output": str(run.bags / f"rec-{stamp}"),
                "storage": args.storage,
                "image_format": args.image_format,
            }
        ),
        run.logs / f"recorder-{stamp}.log",
        env,
    )
    tracker_params = {
        "policy": args.policy,
        "history_source": args.history_source,
        "seed": run.seed,
        "use_sim_time": True,
        # The bridge renders on the same cores: one torch thread does not stall at
        # OpenMP barriers (docs/benchmarks.md, policy latency under contention).
        "threads": 1,
    }
    if args.checkpoint:
        tracker_params["checkpoint"] = args.checkpoint
    tracker = _start(
        ["ros2", "run", "cosfly_policy", "tracker"] + _ros_args(tracker_params),
        run.logs / f"tracker-{stamp}.log",
        env,
    )
    watcher = StatusWatcher(domain)
    # Give the recorder and tracker time to discover the graph before the first frame.
    time.sleep(3.0)
    bridge = _start(
        ["ros2", "run", "cosfly_sim", "bridge"]
        + _ros_args(
            {
                "suite": args.suite,
                "episode": ",".join(run.episode_ids),
                "mode": args.mode,
                "realtime_factor": args.realtime_factor,
                "exit_when_done": True,
                # The tracker and the recorder on truth, status and image: an episode
                # starts only once both are matched, so a loaded machine loses no frame.
                "wait_for_subscribers": 2,
            }
        ),
        run.logs / f"bridge-{stamp}.log",
        env,
    )
    deadline = time.monotonic() + args.episode_timeout * len(run.episode_ids)
    done_before = 0
    shown = None
    try:
        while bridge.poll() is None and time.monotonic() < deadline:
            time.sleep(0.5)
            if on_tick is not None:
                on_tick(
                    {"bridge": bridge, "tracker": tracker, "recorder": recorder},
                    set(watcher.finished),
                )
            finished = len(set(watcher.finished) & set(run.episode_ids))
            if finished > done_before:
                bar.update(finished - done_before)
                done_before = finished
            if watcher.current != shown:
                shown = watcher.current
                bar.set_postfix_str(f"seed {run.seed} {shown}")
            for name, proc in (("tracker", tracker), ("recorder", recorder)):
                if proc.poll() is not None:
                    tqdm.write(
                        f"[benchmark] the {name} exited early (code {proc.returncode}); see {run.logs}"
                    )
                    return len(set(watcher.finished) & set(run.episode_ids))
        if bridge.poll() is None:
            tqdm.write(
                f"[benchmark] timed out after {args.episode_timeout:.0f} s per episode; stopping"
            )
        # Let the last frames reach the recorder before it closes its segment.
        time.sleep(2.0)
    finally:
        _stop(bridge)
        _stop(tracker)
        _stop(recorder)
        watcher.close()
        finished = len(set(watcher.finished) & set(run.episode_ids))
        bar.update(max(0, finished - done_before))
    return finished


def _fly_remote(run: Run, args: argparse.Namespace) -> int:
    """A Ray task: its progress bar cannot reach the driver, so it reports a count."""
    return fly(run, args, tqdm(disable=True))


def fly_shards(shards: Sequence[Run], args: argparse.Namespace, bar: tqdm) -> None:
    """Fly every shard at once: threads here, or Ray tasks with ``--ray``."""
    if len(shards) == 1 and args.ray == "off":
        fly(shards[0], args, bar)
        return
    if args.ray == "off":
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(len(shards)) as pool:
            for future in [pool.submit(fly, shard, args, bar) for shard in shards]:
                future.result()
        return
    import ray

    owns = not ray.is_initialized()
    if owns:
        if args.ray == "local":
            ray.init(num_cpus=max(1, args.workers), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=args.ray, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_fly_remote)
        pending = {task.remote(shard, args): shard for shard in shards}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            shard = pending.pop(ready[0])
            try:
                bar.update(ray.get(ready[0]))
            except Exception as exc:  # a dead worker loses only its own episodes
                tqdm.write(f"[benchmark] {shard.shard} failed ({type(exc).__name__}: {exc}); "
                           f"its {len(shard.episode_ids)} episode(s) stay unrecorded")  # fmt: skip
    finally:
        if owns:
            ray.shutdown()


def evaluate(out: Path, runs: Sequence[Run], plots: bool) -> int:
    """Score each seed's bags, then pool the seeds into DIR/report.*."""
    from cosfly_eval import cli

    recorded = [r for r in runs if r.bags.exists()]
    if not recorded:
        print("scripts/benchmark: nothing was recorded", file=sys.stderr)
        return 1
    tables = ["--csv", str(out / "report.csv"), "--markdown", str(out / "report.md"), "-q"]
    if len(recorded) == 1:
        run = recorded[0]
        argv = [str(run.bags), "--run", f"seed-{run.seed}", "--json", str(out / "report.json")]
        if plots:
            argv += ["--plots", str(out / "plots")]
        return cli.main(argv + tables)
    per_seed = []
    for i, run in enumerate(recorded):
        argv = [
            str(run.bags),
            "--run",
            f"seed-{run.seed}",
            "--json",
            str(run.root / "report.json"),
            "-q",
        ]
        if plots and i == 0:
            argv += ["--plots", str(out / "plots")]
        code = cli.main(argv)
        if code != 0:
            return code
        per_seed.append(str(run.root / "report.json"))
    return cli.main([*per_seed, "--merge", "--json", str(out / "report.json"), *tables])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")
    episode_ids = select_episodes(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "benchmark.json").write_text(
        json.dumps(
            {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, indent=2
        )
    )
    runs = [Run(seed, [], args.out / f"seed-{seed}") for seed in args.seeds]
    total = 0
    for run in runs:
        done = recorded_episodes(run.bags)
        run.episode_ids = [e for e in episode_ids if e not in done]
        if done & set(episode_ids):
            print(
                f"[benchmark] seed {run.seed}: {len(done & set(episode_ids))} episode(s) already recorded, skipped"
            )
        total += len(run.episode_ids)
    workers = f", {args.workers} worker(s)" if args.workers > 1 or args.ray != "off" else ""
    if args.ray != "off":
        workers += f" on Ray ({args.ray})"
    print(
        f"[benchmark] {args.policy} on {args.suite}: {len(episode_ids)} episode(s) x {len(runs)} seed(s), mode {args.mode}{workers}"
    )
    with tqdm(total=total, unit="episode", desc="benchmark") as bar:
        for run in runs:
            if run.episode_ids:
                fly_shards(run.shards(args.workers), args, bar)
    code = evaluate(args.out, runs, plots=not args.no_plots)
    print(f"[benchmark] report: {args.out / 'report.json'}, tables: {args.out / 'report.md'}")
    return code


if __name__ == "__main__":
    sys.exit(main())

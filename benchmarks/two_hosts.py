"""The lock-step graph across two network hosts on DDS, emulated on one machine.

Two network namespaces joined by a veth pair stand for the hosts (10.77.0.1/24 and 10.77.0.2/24):
host A runs the plant and the recorder, host B the controller and the generator, each side pinned
to a core of its own. Fast DDS talks UDPv4 only, without shared memory and without multicast:
discovery by unicast initial peers (config/fastdds_two_hosts.xml, docs/two_hosts.md). The scan is
recorded to MCAP on host A and compared with the offline simulator's samples, bit for bit; the
same scan run by ``piezo-scanner run --processes`` on one host gives the reference RTF.

    python -m benchmarks.two_hosts [--duration 0.25] [--delay-us 200 500] [--json]
    bash scripts/two_hosts.sh ...          (the same; root, and the ip command of iproute2)

:func:`figures` returns the figures as a dict (for the benchmark). The namespaces are removed
whatever happens (an error, Ctrl-C, SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROFILE = os.path.join(ROOT, "config", "fastdds_two_hosts.xml")
ADDRESSES = ("10.77.0.1", "10.77.0.2")  # host A (plant, recorder), host B (controller, generator)
PREFIX_LEN = 24
# the scan of the README's main job: PVPF with closed-loop feed-forward and the slow y ramp
SCAN_ARGS = ("--controller", "pvpf", "--feedforward", "closed-loop", "--y-amplitude", "10")
DDS_ENV = ("PIEZO_SCANNER_DDS_ADDRESS", "PIEZO_SCANNER_DDS_PEER")  # what the profile reads
# variables that would override the profile's transports or discovery
CLEARED_ENV = (
    "ROS_STATIC_PEERS",
    "ROS_LOCALHOST_ONLY",
    "FASTDDS_BUILTIN_TRANSPORTS",
    "FASTDDS_DEFAULT_PROFILES_FILE",
    "ROS_DISCOVERY_SERVER",
)


class TwoHostsError(Exception):
    """Something the emulated hosts cannot do; its text is one line."""


def _ip(*args: str) -> str:
    """``ip ARGS``; a TwoHostsError with its error line when it fails."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        err = (r.stderr.strip() or r.stdout.strip() or f"exit {r.returncode}").splitlines()[0]
        raise TwoHostsError(f"ip {' '.join(args)}: {err}")
    return r.stdout


def unavailable() -> str | None:
    """Why network namespaces cannot be made here (one line), or None when they can: the ip
    command exists, this process is root, and ``ip netns add`` works (a probe namespace, removed
    at once)."""
    if shutil.which("ip") is None:
        return "the ip command is missing (Debian: apt-get install iproute2)"
    if os.geteuid() != 0:
        return "ip netns needs root"
    name = f"piezo-probe-{os.getpid()}"
    try:
        _ip("netns", "add", name)
    except TwoHostsError as exc:
        return f"ip netns not permitted: {exc}"
    except (OSError, subprocess.SubprocessError) as exc:
        return f"ip netns not permitted: {exc}"
    try:
        _ip("netns", "del", name)
    except TwoHostsError as exc:
        return f"ip netns del failed: {exc}"
    return None


class Hosts:
    """Two network namespaces (``piezo-a-TAG``, ``piezo-b-TAG``) joined by a veth pair, with lo up
    in each; a context manager that always removes them, and every process left in them."""

    def __init__(self, tag: str):
        self.ns = (f"piezo-a-{tag}", f"piezo-b-{tag}")
        self.veth = (f"pza{tag}"[:15], f"pzb{tag}"[:15])  # interface names: 15 characters at most
        self.addresses = ADDRESSES

    def __enter__(self) -> "Hosts":
        reason = unavailable()
        if reason:
            raise TwoHostsError(reason)
        try:
            for ns in self.ns:
                _ip("netns", "add", ns)
            _ip("link", "add", self.veth[0], "type", "veth", "peer", "name", self.veth[1])
            for ns, dev, addr in zip(self.ns, self.veth, self.addresses):
                _ip("link", "set", dev, "netns", ns)
                _ip("-n", ns, "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def exec_in(self, host: int) -> list[str]:
        """The command prefix that runs a program on host 0 (A) or 1 (B)."""
        return ["ip", "netns", "exec", self.ns[host]]

    def close(self) -> None:
        """Kill what still runs in the namespaces, remove them (the veth pair goes with them)."""
        for ns in self.ns:
            r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            for pid in r.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        # a veth end still in this namespace (set-up interrupted before it was moved)
        subprocess.run(["ip", "link", "del", self.veth[0]], capture_output=True)

    def left(self) -> list[str]:
        """The namespaces of these hosts that still exist."""
        r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
        names = {line.split()[0] for line in r.stdout.splitlines() if line.strip()}
        return [ns for ns in self.ns if ns in names]


def host_env(address: str, peer: str, domain_id: int) -> dict:
    """The environment of a node process on the host at ``address`` that talks to ``peer``: the
    two-host profile, and nothing that would override its transports or discovery."""
    env = {k: v for k, v in os.environ.items() if k not in CLEARED_ENV}
    env.update(
        FASTRTPS_DEFAULT_PROFILES_FILE=PROFILE,
        PIEZO_SCANNER_DDS_ADDRESS=address,
        PIEZO_SCANNER_DDS_PEER=peer,
        ROS_AUTOMATIC_DISCOVERY_RANGE="SYSTEM_DEFAULT",
        ROS_DOMAIN_ID=str(domain_id),
        RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
    )
    return env


def _domain_id() -> int:
    try:
        return int(os.environ.get("ROS_DOMAIN_ID", "42"))
    except ValueError:
        return 42


def _spec(config: str, duration_s: float):
    """The ScanSpec of ``piezo-scanner run --config C --duration D`` with SCAN_ARGS."""
    from piezo_scanner.app.cli import build_parser
    from piezo_scanner.app.cli.common import scan_spec

    args = ["run", "--config", config, "--duration", repr(duration_s), *SCAN_ARGS]
    return scan_spec(build_parser().parse_args(args))


def _tail(path: str, lines: int = 15) -> str:
    try:
        with open(path, errors="replace") as fh:
            return "".join(fh.readlines()[-lines:])
    except OSError:
        return ""


class _Procs:
    """Node processes, each in a session of its own with its output in a log file."""

    def __init__(self, log_dir: str):
        self.log_dir = log_dir
        self.p: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: list[str], env: dict) -> None:
        from piezo_scanner.ros.lifecycle import child_env

        log = open(os.path.join(self.log_dir, f"{name}.log"), "w")
        self.p[name] = subprocess.Popen(
            cmd,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=child_env(env),
        )
        log.close()

    def failure(self, name: str) -> str:
        """One line: how node ``name`` ended, its last line of output, where its log is."""
        p = self.p[name]
        log = os.path.join(self.log_dir, f"{name}.log")
        tail = _tail(log).strip().splitlines()
        last = tail[-1] if tail else "no output"
        return f"{name} exited with code {p.returncode}: {last} (log: {log})"

    def stop(self, names, timeout_s: float = 10.0) -> None:
        """SIGINT to each of ``names`` still running, then SIGKILL after ``timeout_s``."""
        for name in names:
            p = self.p.get(name)
            if p is not None and p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        for name in names:
            p = self.p.get(name)
            if p is None:
                continue
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()

    def close(self) -> None:
        self.stop(list(self.p), timeout_s=5.0)


def scan_two_hosts(
    hosts: Hosts,
    config: str,
    duration_s: float,
    out: str,
    log_dir: str,
    delay_us: float = 0.0,
    timeout_s: float = 120.0,
) -> dict:
    """One scan across ``hosts``: the plant and the recorder on host A (core 0), the controller
    and the generator on host B (core 1); with ``delay_us``, the controller sleeps that long
    before each drive it publishes. Its figures: samples, gaps, RTFs, wall time, exit codes."""
    from piezo_scanner.core.config import cfg_path
    from piezo_scanner.recordings.read import load
    from piezo_scanner.ros.cpu import allowed_cores
    from piezo_scanner.ros.processes import node_command, recorder_command
    from piezo_scanner.ros.run_graph import prepare

    log_dir = os.path.join(log_dir, os.path.splitext(os.path.basename(out))[0] + "_logs")
    os.makedirs(log_dir, exist_ok=True)
    spec = _spec(config, duration_s)
    cfg, n, ov = prepare(config, spec)
    path = os.path.abspath(cfg_path(config))
    ov["min_subscribers"] = 2  # the peer and the recorder
    cores = allowed_cores()
    core = (cores[0], cores[1]) if len(cores) >= 2 else (-1, -1)
    domain = _domain_id()
    a, b = hosts.addresses
    env = (host_env(a, b, domain), host_env(b, a, domain))

    def on(host: int, cmd: list[str], pin: bool) -> list[str]:
        taskset = ["taskset", "-c", str(core[host])] if pin and core[host] >= 0 else []
        return hosts.exec_in(host) + taskset + cmd

    rec = recorder_command(
        {
            "output": os.path.abspath(out),
            "force": True,
            "loop_rate_hz": float(cfg.rate_hz),
            "config_file": path,
        }
    )
    plant = node_command("plant_emulator", path, dict(ov, cpu_core=core[0]), pin=False)
    gen = node_command("raster_generator", path, ov, pin=False)
    ctrl = node_command("pvpf_controller", path, dict(ov, cpu_core=core[1]), pin=False)
    stats = os.path.join(log_dir, f"delay_{delay_us:g}us.json")
    if delay_us > 0:
        # the same node with a measured sleep before each drive (DelayedController below)
        ros_args = ctrl[ctrl.index("--ros-args") :]
        ctrl = [sys.executable, "-m", "benchmarks.two_hosts", "delayed-controller"]
        ctrl += [repr(float(delay_us)), stats, *ros_args]
    procs = _Procs(log_dir)
    t0 = time.monotonic()
    t_end = None
    try:
        procs.start("recorder", on(0, rec, True), env[0])
        procs.start("raster_generator", on(1, gen, True), env[1])
        procs.start("pvpf_controller", on(1, ctrl, False), env[1])
        procs.start("plant_emulator", on(0, plant, False), env[0])
        loop = ("plant_emulator", "pvpf_controller")
        while True:
            for name, p in procs.p.items():
                if p.poll() is not None and p.returncode != 0:
                    raise TwoHostsError(procs.failure(name))
            # the recorder exits 0 by itself once it holds the scan's last sample (end_with_scan):
            # the scan is over when it and the loop's two nodes are
            if all(procs.p[k].poll() is not None for k in loop):
                t_end = time.monotonic()
                break
            if time.monotonic() - t0 > timeout_s:
                raise TwoHostsError(
                    f"the scan did not end within {timeout_s:g} s (logs: {log_dir}; the plant: "
                    f"{_tail(os.path.join(log_dir, 'plant_emulator.log'), 1).strip()})"
                )
            time.sleep(0.05)
        procs.stop(["raster_generator"])
        procs.stop(["recorder"], timeout_s=60.0)
        if procs.p["recorder"].returncode != 0:
            raise TwoHostsError(procs.failure("recorder"))
    finally:
        procs.close()
    recording = load(out)
    smp = recording.samples()
    res = {
        "samples": int(smp.n),
        "samples_expected": n,
        "complete": bool(smp.n == n and smp.complete),
        "gaps": {k: v[:5] for k, v in smp.gaps.items() if v},
        "duplicates": dict(recording.duplicates),
        "rtf": recording.real_time_factor,
        "rtf_with_startup": n / cfg.rate_hz / (t_end - t0),
        "wall_s": t_end - t0,
        "exit_codes": {k: p.returncode for k, p in procs.p.items()},
        "cores": {"host_a": core[0], "host_b": core[1]},
    }
    if delay_us > 0:
        with open(stats) as fh:
            slept = json.load(fh)
        res["delay_us"] = float(delay_us)
        res["measured_sleep_us"] = slept["mean_us"]
        res["delayed_drives"] = slept["count"]
    return res


def offline(config: str, duration_s: float, out: str) -> None:
    """``piezo-scanner simulate`` of the same scan (stepped per sample, as the graph) to ``out``."""
    cmd = [sys.executable, "-m", "piezo_scanner.app.cli", "simulate", "--config", config]
    cmd += ["--duration", repr(duration_s), *SCAN_ARGS, "--method", "stepped", "--out", out]
    r = subprocess.run(cmd + ["--force"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise TwoHostsError(f"piezo-scanner simulate exited with code {r.returncode}: {last}")


def one_host(config: str, duration_s: float, out: str, timeout_s: float = 300.0) -> dict:
    """The same scan by ``piezo-scanner run --processes`` on this host (shared memory, localhost
    discovery): the RTF of its recording and of its collector."""
    from piezo_scanner.recordings.read import load

    env = {k: v for k, v in os.environ.items() if k not in CLEARED_ENV + DDS_ENV}
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)  # the package's own profile
    env.update(ROS_DOMAIN_ID=str(_domain_id()), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    cmd = [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--processes", "--config", config]
    cmd += ["--duration", repr(duration_s), *SCAN_ARGS, "--out", out, "--force", "--quiet"]
    r = subprocess.run(
        cmd + ["--json"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s
    )
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise TwoHostsError(
            f"piezo-scanner run --processes exited with code {r.returncode}: {last}"
        )
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    return {
        "rtf": load(out).real_time_factor,
        "rtf_collector": summary["real_time_factor"],
        "samples": summary["samples"],
    }


def same_samples(path: str, reference: str) -> bool:
    """The drive and measurement arrays of two recordings are equal, bit for bit."""
    import numpy as np

    from piezo_scanner.recordings.read import load

    a, b = load(path).samples(), load(reference).samples()
    return bool(a.n == b.n and np.array_equal(a.u, b.u) and np.array_equal(a.m, b.m))


def figures(
    config: str = "config/voltage.yaml",
    duration_s: float = 0.25,
    delays_us=(),
    with_one_host: bool = True,
    repeats: int = 1,
    tag: str | None = None,
    work_dir: str | None = None,
    progress=None,
) -> dict:
    """The scan across two emulated hosts and its figures: ``rtf_two_hosts`` (simulated over wall
    time between the first and the last recorded measurement; the median of ``repeats`` scans),
    ``rtf_one_host`` (the same for ``run --processes`` on one host, the runs interleaved with the
    two-host ones), ``samples``, ``complete`` (every sample recorded, no gap, in every scan),
    ``bit_for_bit`` (every scan has the offline simulator's drive and measurements), and per
    ``delays_us`` entry the RTF with that sleep before each drive. ``tag`` names the namespaces
    (default: this process's id); ``work_dir`` keeps the recordings and logs (default: a temporary
    directory, removed). A TwoHostsError when the hosts cannot be made or a node fails."""
    import statistics

    def say(text: str) -> None:
        if progress is not None:
            progress(text)

    tmp = None
    if work_dir is None:
        tmp = work_dir = tempfile.mkdtemp(prefix="two_hosts_")
    os.makedirs(work_dir, exist_ok=True)
    tag = tag or str(os.getpid())
    if os.path.exists(config):
        config = os.path.abspath(config)  # the node processes run in the checkout
    done = False
    try:
        reason = unavailable()
        if reason:
            raise TwoHostsError(reason)
        ref = os.path.join(work_dir, "offline.mcap")
        say(f"offline simulator: {duration_s:g} s simulated")
        offline(config, duration_s, ref)
        res: dict = {"duration_s": duration_s, "config": config, "repeats": repeats}
        two_runs, one_runs = [], []
        with Hosts(tag) as hosts:
            res["namespaces"] = list(hosts.ns)
            res["addresses"] = list(hosts.addresses)
            say(
                f"two hosts: {hosts.ns[0]} ({hosts.addresses[0]}), {hosts.ns[1]} "
                f"({hosts.addresses[1]}); UDPv4, initial peers"
            )
            for i in range(repeats):
                out = os.path.join(work_dir, f"two_hosts_{i}.mcap")
                two = scan_two_hosts(hosts, config, duration_s, out, work_dir)
                two["bit_for_bit"] = two["complete"] and same_samples(out, ref)
                two_runs.append(two)
                say(f"two hosts: RTF {two['rtf']:.3f}, {two['samples']} samples")
                if with_one_host:
                    out1 = os.path.join(work_dir, f"one_host_{i}.mcap")
                    one = one_host(config, duration_s, out1)
                    one["bit_for_bit"] = same_samples(out1, ref)
                    one_runs.append(one)
                    say(f"one host (run --processes): RTF {one['rtf']:.3f}")
            res["delays"] = []
            for d in delays_us:
                out_d = os.path.join(work_dir, f"two_hosts_delay_{d:g}us.mcap")
                r = scan_two_hosts(hosts, config, duration_s, out_d, work_dir, delay_us=d)
                r["bit_for_bit"] = r["complete"] and same_samples(out_d, ref)
                res["delays"].append(
                    {k: r[k] for k in ("delay_us", "measured_sleep_us", "rtf", "samples")}
                    | {"bit_for_bit": r["bit_for_bit"]}
                )
                say(
                    f"two hosts, {d:g} us sleep per drive ({r['measured_sleep_us']:.0f} us "
                    f"measured): RTF {r['rtf']:.3f}"
                )
        res.update(
            rtf_two_hosts=statistics.median(r["rtf"] for r in two_runs),
            rtf_two_hosts_runs=[r["rtf"] for r in two_runs],
            rtf_two_hosts_with_startup=statistics.median(r["rtf_with_startup"] for r in two_runs),
            wall_s_two_hosts=statistics.median(r["wall_s"] for r in two_runs),
            samples=min(r["samples"] for r in two_runs),
            samples_expected=two_runs[0]["samples_expected"],
            complete=all(r["complete"] for r in two_runs),
            gaps=[r["gaps"] for r in two_runs if r["gaps"]],
            bit_for_bit=all(r["bit_for_bit"] for r in two_runs),
            cores=two_runs[0]["cores"],
        )
        if one_runs:
            rtf1 = statistics.median(r["rtf"] for r in one_runs)
            res.update(
                rtf_one_host=rtf1,
                rtf_one_host_runs=[r["rtf"] for r in one_runs],
                rtf_one_host_collector=statistics.median(r["rtf_collector"] for r in one_runs),
                one_host_bit_for_bit=all(r["bit_for_bit"] for r in one_runs),
                rtf_ratio=res["rtf_two_hosts"] / rtf1 if rtf1 > 0 else 0.0,
            )
        done = True
        return res
    except KeyboardInterrupt:
        done = True  # nothing to look at
        raise
    finally:
        if tmp is not None and done:  # after a failure the logs it names stay
            shutil.rmtree(tmp, ignore_errors=True)


def _delayed_controller(argv: list[str]) -> None:
    """``delayed-controller DELAY_US STATS_JSON --ros-args ...``: the pvpf_controller node, sleeping
    DELAY_US before each drive it publishes; the sleeps measured go to STATS_JSON at its end."""
    from piezo_scanner.ros.lifecycle import run_node
    from piezo_scanner.ros.pvpf_controller_node import PVPFController

    delay_s, stats = float(argv[2]) * 1e-6, argv[3]

    class DelayedController(PVPFController):
        slept_s = 0.0
        count = 0

        def publish_sample(self, data: bytes) -> bool:
            t = time.perf_counter()
            time.sleep(delay_s)
            self.slept_s += time.perf_counter() - t
            self.count += 1
            return super().publish_sample(data)

        def finish(self, *args, **kwargs):
            mean = self.slept_s / self.count * 1e6 if self.count else 0.0
            with open(stats, "w") as fh:
                json.dump({"count": self.count, "mean_us": mean}, fh)
            return super().finish(*args, **kwargs)

    run_node(DelayedController, argv)


def _on_signal(signum, _frame):
    """The first SIGINT, SIGTERM or SIGHUP ends the run through its clean-up; later ones are
    ignored, so that they cannot cut the clean-up short."""
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv=None) -> int:
    """The command line (``--help``); exit 0 when every scan gave the offline samples."""
    argv = sys.argv if argv is None else argv
    if len(argv) > 1 and argv[1] == "delayed-controller":
        _delayed_controller(argv)
        return 0
    ap = argparse.ArgumentParser(
        prog="two_hosts",
        description="the lock-step graph across two emulated network hosts (network namespaces)",
    )
    ap.add_argument("--config", default="config/voltage.yaml", help="ROS 2 params YAML")
    ap.add_argument("--duration", type=float, default=0.25, help="simulated time, s")
    ap.add_argument(
        "--delay-us",
        type=float,
        nargs="*",
        default=[],
        help="extra scans with this sleep, us, before each drive of the controller",
    )
    ap.add_argument("--no-one-host", action="store_true", help="skip the one-host reference run")
    ap.add_argument(
        "--repeats", type=int, default=1, help="scans of each kind (the RTFs are medians)"
    )
    ap.add_argument("--tag", help="suffix of the namespace names (default: this process's id)")
    ap.add_argument("--keep", metavar="DIR", help="keep the recordings and node logs in DIR")
    ap.add_argument("--json", action="store_true", help="end with one JSON line of the figures")
    args = ap.parse_args(argv[1:])
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, _on_signal)
    try:
        res = figures(
            args.config,
            args.duration,
            args.delay_us,
            not args.no_one_host,
            max(1, args.repeats),
            args.tag,
            args.keep,
            progress=lambda t: print(f"[two_hosts] {t}", file=sys.stderr, flush=True),
        )
    except TwoHostsError as exc:
        print(f"two_hosts: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("two_hosts: interrupted (namespaces removed)", file=sys.stderr)
        return 130
    print(
        f"samples {res['samples']}/{res['samples_expected']}, complete {res['complete']}, "
        f"bit for bit {res['bit_for_bit']}"
    )
    line = f"RTF two hosts {res['rtf_two_hosts']:.3f}"
    if "rtf_one_host" in res:
        line += f", one host {res['rtf_one_host']:.3f} (ratio {res['rtf_ratio']:.2f})"
    print(line)
    for d in res["delays"]:
        print(
            f"RTF two hosts, {d['delay_us']:g} us sleep per drive "
            f"({d['measured_sleep_us']:.0f} us measured): {d['rtf']:.3f}, "
            f"bit for bit {d['bit_for_bit']}"
        )
    if args.json:
        print(json.dumps(res))
    bad = [] if res["complete"] and res["bit_for_bit"] else ["the two-host scan"]
    bad += [f"the {d['delay_us']:g} us scan" for d in res["delays"] if not d["bit_for_bit"]]
    if bad:
        print(
            f"two_hosts: {', '.join(bad)} did not give the offline samples bit for bit",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

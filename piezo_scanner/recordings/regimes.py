"""The regimes of a recorded run: stretches of samples over which the controller and the scan stayed
as they were set.

A run changes regime when the controller is switched on or off (``controller.enabled``), the
scan is changed (``scan.*``, ``ros2 param set`` on the generator) or the plant's injected
imperfections are (``inject.*``, docs/injection.md) while it runs. The boundaries are exact, but
an injection's:

* a controller switch at the sample its status reports (``controller_switch_sample``, the sample
  boundary at which the loop took it);
* a scan change at the first reference block that differs from what the previous scan gives: the
  generator applies a change from its next block on, and a block depends on its index and the scan
  alone (:class:`piezo_scanner.instrument.reference.ReferenceGenerator`), so the recorded blocks are
  compared with the old scan's from the block the recorder received after the change
  (``first_block_after``, a few blocks earlier to be safe);
* an injection's change at the sample after the newest the recorder had seen when its parameter
  event came (``sample_seen``): to within the recorder's lag.

The changes come from the recorder's ``piezo_scanner.graph`` metadata (parameter events,
:mod:`piezo_scanner.ros.graph_watch`) and from the recorded status.
"""

from __future__ import annotations

import numpy as np

from piezo_scanner.scan.params import spec_from_params
from piezo_scanner.scan.reference import ReferenceGenerator

REGIME_PREFIXES = ("scan.", "controller.", "law", "law.", "inject.")
SEARCH_BACK_BLOCKS = 3  # blocks before first_block_after searched for the boundary


def graph_metadata(rec) -> dict:
    """The recorder's ``piezo_scanner.graph`` record: node parameters and parameter events."""
    return rec.metadata.get("piezo_scanner.graph", {}) or {}


def initial_parameters(rec) -> dict:
    """node short name -> the parameters the node started with, as the recorder learnt them from
    the graph: its first parameter snapshot, with the values it declared where the recorder heard
    them (a declaration is the start value; a snapshot may follow a change)."""
    out = {}
    for full, d in (graph_metadata(rec).get("node_parameters") or {}).items():
        values = dict((d.get("snapshots") or [{}])[0].get("parameters", {}))
        values.update(d.get("declared") or {})
        if values:
            out[full.rsplit("/", 1)[-1]] = dict(values)
    return out


def overrides_from_nodes(nodes: dict) -> dict:
    """The run's overrides (scan.*, controller.*, law, law.*, perturb, max_samples) from the nodes'
    parameters: the scan from the generator, the controller's state and its law from the
    controller, the perturbation from the plant."""
    ov = {}
    for name, keys in (
        ("plant_emulator", ("perturb", "max_samples", "inject.")),
        ("raster_generator", REGIME_PREFIXES),
        ("pvpf_controller", ("controller.", "law", "law.")),
    ):
        for k, v in nodes.get(name, {}).items():
            if any(k == p or (p.endswith(".") and k.startswith(p)) for p in keys):
                ov[k] = v
    return ov


def _controller_switches(rec) -> list[tuple[int, bool]]:
    """(sample, enabled) of every controller switch the controller's status reports."""
    seen = {}
    for s in rec.status:
        if s.get("node", "").endswith("pvpf_controller") and s.get("controller_switch_sample"):
            seen[int(s["controller_switch_sample"])] = bool(s["controller_enabled"])
    return sorted(seen.items())


def _scan_boundary(starts: list, event: dict, after: int, differs) -> int | None:
    """The first block start at or after ``after`` (and near the event) whose recorded reference
    differs from the old scan's (``differs(start)``): where the change took effect. ``starts``:
    the loop generator's block starts, sorted."""
    starts = [k for k in starts if k >= after]
    if not starts:
        return None
    hint = event.get("first_block_after")
    if hint is None:
        hint = event.get("sample_seen", after)
    i0 = max(
        0, next((i for i, k in enumerate(starts) if k >= hint), len(starts)) - SEARCH_BACK_BLOCKS
    )
    for k in starts[i0:]:
        if differs(k):
            return k
    return None


def scan_changes(rec, ov: dict) -> list[tuple[dict, dict, object]]:
    """(event, the scan values it changed, the scan before it: a ScanSpec) of each change of the
    scan that the generator's parameter events report, in order: from the recording's metadata
    alone (``ov``: the run's overrides)."""

    out = []
    current = dict(ov)
    for e in graph_metadata(rec).get("parameter_events") or []:
        if not e.get("node", "").endswith("raster_generator"):
            continue
        new = {k: v for k, v in e.get("changed", {}).items() if k.startswith("scan.")}
        if not new:
            continue
        spec_old = spec_from_params(current)
        start = spec_from_params(ov)
        spec_old.frame_s, spec_old.controller = start.frame_s, start.controller
        spec_old.law_params = start.law_params
        out.append((e, new, spec_old))
        current.update(new)
    return out


def block_differs(block, gen, start: int) -> bool:
    """Whether a recorded reference block (x, y, desired d_x) of samples from ``start`` differs
    from what the generator ``gen`` (reference.ReferenceGenerator) gives for them."""
    x, y, desired = block
    rx, ry, _, dd = gen.block(start, len(x))
    return not bool(
        np.allclose(x, rx, rtol=1e-9, atol=1e-12)
        and np.allclose(y, ry, rtol=1e-9, atol=1e-12)
        and np.allclose(desired, dd, rtol=1e-9, atol=1e-18)
    )


def find_regimes(rec, cfg, ov: dict, n: int, starts=None, differs=None) -> list[dict]:
    """The regimes of samples 0 .. n - 1: [{"first_sample", "last_sample", "overrides", "changed"}]
    in order; one regime when nothing was changed while the run went.

    ``starts`` (sorted) and ``differs(i, spec_old, start)`` (whether the block at ``start`` differs
    from the scan before change ``i`` of :func:`scan_changes`) stand for the recording's reference
    blocks where ``rec`` does not hold them; by default, ``rec.reference``'s."""

    if starts is None:
        starts = sorted(rec.reference)
    if differs is None:
        gens: dict = {}

        def differs(i, spec_old, k):
            if i not in gens:
                gens[i] = ReferenceGenerator(cfg, spec_old)
            return block_differs(rec.reference[k], gens[i], k)

    changes: list[tuple[int, dict, str]] = []  # (sample, new values, what)
    switches = _controller_switches(rec)
    for k, on in switches:
        changes.append((k, {"controller.enabled": on}, f"controller {'on' if on else 'off'}"))
    events = graph_metadata(rec).get("parameter_events") or []
    if (
        not switches
    ):  # no controller status recorded: the event's sample, to within the recorder's lag
        for e in events:
            if e.get("node", "").endswith("pvpf_controller") and "controller.enabled" in e.get(
                "changed", {}
            ):
                on = bool(e["changed"]["controller.enabled"])
                what = (
                    f"controller {'on' if on else 'off'} (from its parameter event: to within "
                    "the recorder's lag)"
                )
                changes.append((int(e.get("sample_seen", 0)) + 1, {"controller.enabled": on}, what))
    for e in events:  # the plant's injections: the event's sample, to within the recorder's lag
        if e.get("node", "").endswith("plant_emulator"):
            new = {k: v for k, v in e.get("changed", {}).items() if k.startswith("inject.")}
            if new:
                what = (
                    ", ".join(f"{a}={b}" for a, b in new.items())
                    + " (from the plant's parameter event: to within the recorder's lag)"
                )
                changes.append((int(e.get("sample_seen", 0)) + 1, new, what))
    after = 0
    for i, (e, new, spec_old) in enumerate(scan_changes(rec, ov)):
        k = _scan_boundary(starts, e, after, lambda k: differs(i, spec_old, k))
        if k is not None:
            changes.append((k, new, ", ".join(f"{a}={b}" for a, b in new.items())))
            after = k
    changes.sort(key=lambda c: c[0])
    base = {"controller.enabled": True, **ov}
    out = [{"first_sample": 0, "overrides": dict(base), "started_by": "start"}]
    for k, new, what in changes:
        k = min(max(k, 0), n)
        if all(out[-1]["overrides"].get(a) == b for a, b in new.items()):
            continue  # no change
        if k > out[-1]["first_sample"]:
            out.append({"first_sample": k, "overrides": dict(out[-1]["overrides"])})
        out[-1]["overrides"].update(new)
        out[-1]["started_by"] = what
    for r, nxt in zip(out, out[1:] + [{"first_sample": n}]):
        r["last_sample"] = nxt["first_sample"] - 1
        r["changed"] = {key: v for key, v in r["overrides"].items() if base.get(key) != v}
    return [r for r in out if r["last_sample"] >= r["first_sample"]]

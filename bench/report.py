"""bench.json → docs/performance.md: the targets, every measured figure, and how cost scales.
Generated, never typed by hand: `bellabot bench` writes both."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

Bench = dict[str, Any]
# What bounds a missed target, from the run's figures and the target's row.
Why = Callable[[Bench, dict[str, Any]], str]


def _get(bench: Bench, *path: str) -> Any:
    value: Any = bench
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


AT_MOST, AT_LEAST = "at most", "at least"


def targets(bench: Bench) -> list[dict[str, Any]]:
    """Each performance target (the pipeline, the stream, the learner step, offline speed):
    measured value, its limit, and met or not."""
    rows = [
        ("contact → command p99 / zenoh floor p99", "≤ 1.5×", ("pipeline_over_floor", "p99"),
         AT_MOST, 1.5, "×"),
        ("each service hop over a bare relay hop (p50)", "≤ 0.15 ms",
         ("hop_overhead_ms", "p50"), AT_MOST, 0.15, "ms"),
        ("contact → command p50, shipped topology", "≤ 1.5 ms",
         ("contact_to_command_ms", "p50"), AT_MOST, 1.5, "ms"),
        ("stream loss at 500 Hz × 20", "0", ("stream", "lost"), AT_MOST, 0, "frames"),
        ("whiskers service CPU at 500 Hz × 20", "≤ 8 % of a core",
         ("stream", "whiskers_cpu_percent"), AT_MOST, 8.0, "%"),
        ("stream headroom", "≥ 20×", ("stream", "headroom"), AT_LEAST, 20.0, "×"),
        ("learner step, 64 fibres", "≤ 15 µs", ("learner_update_us", "64"), AT_MOST, 15.0, "µs"),
        ("learner step, 4096 fibres", "≤ 50 µs", ("learner_update_us", "4096"), AT_MOST, 50.0,
         "µs"),
        ("offline calibration, paper learner", "≥ 20,000 contacts/s",
         ("offline_contacts_per_second_by_learner", "paper"), AT_LEAST, 20000.0, "contacts/s"),
        ("offline calibration, geometry learner", "≥ 5,000 contacts/s",
         ("offline_contacts_per_second_by_learner", "geometry"), AT_LEAST, 5000.0,
         "contacts/s"),
        ("`bellabot compare`", "≤ 15 s", ("compare_seconds",), AT_MOST, 15.0, "s"),
        ("`bellabot --help` start", "≤ 0.5 s", ("cli_start_seconds", "--help"), AT_MOST, 0.5,
         "s"),
        ("emulator CPU in the demo", "≤ 25 % of a core", ("emulator_cpu_percent",), AT_MOST,
         25.0, "%"),
        ("software share of the behaviour cycle", "≤ 10 %", ("cycle", "software_share"),
         AT_MOST, 0.10, "(fraction)"),
    ]  # fmt: skip
    table = []
    for name, target, path, direction, limit, unit in rows:
        value = _get(bench, *path)
        table.append(
            {
                "name": name,
                "target": target,
                "measured": value,
                "unit": unit,
                "limit": limit,
                "direction": direction,
                "met": None if value is None else _holds(value, direction, limit),
            }
        )
    return table


def _holds(value: float, direction: str, limit: float) -> bool:
    return bool(value <= limit if direction == AT_MOST else value >= limit)


def fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 100 else f"{value:,.0f}"
    return str(value)


def _spread(stats: dict, key: str) -> str:
    low_high = (stats.get("spread") or {}).get(key)
    return f"{fmt(low_high[0])}-{fmt(low_high[1])}" if low_high else "—"


def _percentile_rows(bench: Bench, names: list[tuple[str, str]]) -> list[str]:
    lines = [
        "| measure | p50 | p99 | p50 over runs | p99 over runs | mean | max | n per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, label in names:
        stats = _get(bench, key) or {}
        lines.append(
            f"| {label} | {fmt(stats.get('p50'))} | {fmt(stats.get('p99'))} | "
            f"{_spread(stats, 'p50')} | {_spread(stats, 'p99')} | "
            f"{fmt(stats.get('mean'))} | {fmt(stats.get('max'))} | {fmt(stats.get('n'))} |"
        )
    return lines


def topology_section(bench: Bench) -> list[str]:
    """The same path with the services joined to zenoh four ways, the shipped one named."""
    topology = bench.get("topology") or {}
    if not topology:
        return []
    lines = [
        "## Topology: clients of the router, or peers; plain or secured",
        "",
        "The same path four ways. **client**: every process a client of the router, each hop "
        "through it (plain tcp on loopback, the demo's way). **peer**: peers that also open "
        "direct links to each other on this host, told where by the router's gossip "
        "(listening on loopback only). **client-tls**: clients with mutual TLS, an identity "
        "each and the rig's access control at the router. **peer-tls**: the shipped rig's "
        "sensor PC (deploy/rig.toml `peer_ports_from`): the router host's processes linked "
        "directly over loopback TLS from explicit endpoints (gossip off), each applying the "
        "access control to every link, and the neck's stand-in a client of the router as "
        "another host's service is. Multicast scouting is off in all four. Medians of "
        f"{topology.get('runs_each')} runs of {topology.get('contacts_per_run')} contacts "
        f"each. Shipped: **{topology.get('default')}**.",
        "",
        "| topology | contact → command p50 | p99 | floor p50 | floor p99 |",
        "|---|---|---|---|---|",
    ]
    commands = topology.get("contact_to_command_ms") or {}
    floors = topology.get("zenoh_floor_ms") or {}
    for name, figure in commands.items():
        floor = floors.get(name) or {}
        lines.append(
            f"| {name} | {fmt(figure.get('p50'))} | {fmt(figure.get('p99'))} | "
            f"{fmt(floor.get('p50'))} | {fmt(floor.get('p99'))} |"
        )
    return [*lines, ""]


def _pair(figure: dict[str, Any] | None) -> str:
    figure = figure or {}
    return f"{fmt(figure.get('p50'))} / {fmt(figure.get('p99'))}"


def rigs_section(bench: Bench) -> list[str]:
    """Several emulated rigs on one router (bench/scaling.py), and what one router carries."""
    scaling = bench.get("scaling") or {}
    points = scaling.get("points") or []
    if not points:
        return []
    lines = [
        "## Several rigs on one router",
        "",
        f"{', '.join(str(p['rigs']) for p in points)} `bellabot demo --join` runs at once on "
        f"one router ({fmt(scaling.get('contacts_per_rig'))} contacts each), each its own rig "
        "namespace, emulator and seven services, all on this machine. Latencies run from the "
        "whiskers service's detection stamp to the message's arrival at the bench's own session "
        "on the router; the router's CPU is taken while every rig was making contacts, and over "
        "the whole runs (start-up included). The bench plays each rig's operator: a run the "
        "orchestrator paused in FAULT (a service silent for more than 0.5 s) is resumed once its "
        "services answer, and counted.",
        "",
        "| rigs | router CPU %, all running | router CPU %, whole runs | contact → bias p50 / "
        "p99 ms | contact → STOP p50 / p99 ms | s per cycle | stream gaps | faults, resumed |",
        "|---|---|---|---|---|---|---|---|",
        *(
            f"| {p['rigs']} | {fmt(p.get('router_cpu_percent'))} | "
            f"{fmt(p.get('router_cpu_percent_whole'))} | {_pair(p.get('contact_to_bias_ms'))} "
            f"| {_pair(p.get('contact_to_stop_ms'))} | {fmt(p.get('seconds_per_cycle'))} | "
            f"{fmt(p.get('stream_seq_gaps'))} | {fmt(p.get('faults'))} |"
            for p in points
        ),
        "",
    ]
    rigs = [rig for p in points for rig in p.get("per_rig", {}).values()]
    reasons = sorted({reason for rig in rigs for reason in rig.get("faults", [])})
    if reasons:
        lines += ["The faults' reasons: " + "; ".join(f"“{r}”" for r in reasons) + ".", ""]
    largest = points[-1]
    share = largest.get("router_cpu_percent") or largest.get("router_cpu_percent_whole")
    if share:
        per_rig = share / largest["rigs"]
        lines += [
            f"**What one router carries.** With {largest['rigs']} rigs the router took "
            f"{fmt(share)} % of a core, {fmt(per_rig)} % per rig: at that rate its own core "
            f"would be full near {100.0 / per_rig:.0f} rigs. That is an extrapolation from this "
            "machine, where every rig's own processes share the two cores with the router, so "
            "the latencies and cycles above grow with the rigs' load on the cores rather than "
            "the router's; a lab whose rigs run on their own PCs meets the router's limit (or "
            "the network's) first. A second router is needed before its core is full, or when "
            "the rigs must not share one failure.",
            "",
        ]
    return lines


def cycle_section(bench: Bench) -> list[str]:
    cycle = bench.get("cycle") or {}
    if not cycle:
        return []
    lines = [
        "## The behaviour cycle",
        "",
        f"A short emulated demo ({cycle.get('trials')} trials, median cycle "
        f"{fmt(cycle.get('cycle_s'))} s): each phase's time beside what the rig physically "
        "needs in it (the moves at the commanded speeds, the explore's way to the contact at "
        f"its speed, the camera's {fmt(cycle.get('settle_s'))} s settle and then its next frame "
        f"at {fmt(cycle.get('camera_fps'))} fps). Software share of the cycle: "
        f"{fmt(cycle.get('software_share'))}.",
        "",
        "| phase | total s | physical s | software s |",
        "|---|---|---|---|",
    ]
    for phase, row in (cycle.get("phases") or {}).items():
        lines.append(
            f"| {phase} | {fmt(row.get('total_s'))} | {fmt(row.get('physical_s'))} | "
            f"{fmt(row.get('software_s'))} |"
        )
    return [*lines, ""]


def render(bench: Bench) -> str:
    machine = bench.get("machine", {})
    lines = [
        "# Performance",
        "",
        f"Generated by `bellabot bench` from `bench.json` ({machine.get('date', '?')}, "
        f"{machine.get('cpus', '?')} CPUs, Python {machine.get('python', '?')}, "
        f"eclipse-zenoh {machine.get('zenoh', '?')}; {bench.get('seconds', 0):.0f} s"
        f"{', quick run' if bench.get('quick') else ''}). Do not edit by hand: run "
        "`bellabot bench --out DIR` to regenerate it.",
        *(
            [
                "",
                f"This machine's speed: a fixed reference workload (Python arithmetic and small "
                f"NumPy calls) took {fmt(machine['reference_ms'])} ms at the start of the run"
                + (
                    f" and {fmt(machine['reference_ms_end'])} ms at its end"
                    if machine.get("reference_ms_end")
                    else ""
                )
                + " (each its fastest of several runs). The same code on a slower machine, or a "
                "virtual one on a busy host, takes longer: compare runs of different days by it "
                "before their figures.",
            ]
            if machine.get("reference_ms")
            else []
        ),
        "",
        "## Targets",
        "",
        "| target | wanted | measured | met |",
        "|---|---|---|---|",
    ]
    for row in bench.get("targets", []):
        met = {True: "yes", False: "**no**", None: "not measured"}[row["met"]]
        lines.append(
            f"| {row['name']} | {row['target']} | {fmt(row['measured'])} {row['unit']} | {met} |"
        )
    detector = bench.get("detector_samples", {})
    lines += ["", *missed(bench)]
    lines += [
        "## Contact → orient command, beside zenoh's floor (ms)",
        "",
        "From the frame that completes the detector's "
        f"{detector.get('n', 'N')} consecutive samples (the samples themselves, "
        f"{fmt(_get(bench, 'detector_samples', 'wait_ms', 'p50'))} ms at "
        f"{fmt(detector.get('rate_hz'))} Hz, are the detector's rule and are not counted) to the "
        "orient command's arrival where the neck listens: emulated board → whiskers → learner "
        "(which works the map's estimate out of the map's belief; the map publishes its own for "
        "the record, off this path) → orchestrator reaction → neck, in the shipped topology "
        f"({_get(bench, 'topology', 'default') or 'client'}, below). The floor is the same "
        "processes and hops as bare relays with the same payload sizes and the same links, in "
        "the same run.",
        "",
        *_percentile_rows(
            bench,
            [
                ("contact_to_command_ms", "contact → orient command"),
                ("contact_to_stop_ms", "contact → neck STOP (one hop fewer)"),
                ("board_to_detection_ms", "board frame → detection in the whiskers service"),
                ("zenoh_floor_ms", "zenoh floor (bare relays)"),
            ],
        ),
        "",
        "Where the pipeline's time goes, hop by hop (arrival of each message at the bench's "
        "subscriber; the first hop starts at the whiskers service's detection time):",
        "",
        "| hop | p50 ms | p99 ms |",
        "|---|---|---|",
        *(
            f"| {hop} | {fmt(stats.get('p50'))} | {fmt(stats.get('p99'))} |"
            for hop, stats in (bench.get("hops_ms") or {}).items()
        ),
        "",
        f"Pipeline / floor: p50 {fmt(_get(bench, 'pipeline_over_floor', 'p50'))}×, "
        f"p99 {fmt(_get(bench, 'pipeline_over_floor', 'p99'))}×. Payload bytes per hop: "
        + ", ".join(f"{k} {v}" for k, v in (bench.get("floor_payload_bytes") or {}).items())
        + ".",
    ]
    lines += ["", *bounds(bench), "", *topology_section(bench), *cycle_section(bench)]
    lines += rigs_section(bench)
    stream = bench.get("stream") or {}
    lines += [
        "",
        "## The whisker stream",
        "",
        f"{fmt(stream.get('whiskers'))} whiskers at {fmt(stream.get('rate_hz'))} Hz for "
        f"{fmt(stream.get('seconds'))} s: {fmt(stream.get('frames_sent'))} frames sent, "
        f"{fmt(stream.get('lost'))} lost, whiskers service at "
        f"{fmt(stream.get('whiskers_cpu_percent'))} % of one core. Largest load with zero loss: "
        f"{fmt(stream.get('max_whiskers_zero_loss'))} whiskers at 500 Hz, "
        f"{fmt(stream.get('max_rate_hz_zero_loss'))} Hz with 20 whiskers "
        f"(headroom {fmt(stream.get('headroom'))}×).",
    ]
    learner = bench.get("learner_update_us") or {}
    checkpoint = bench.get("learner_checkpoint_ms") or {}
    lines += [
        "",
        "## The learner step (bias + learning, µs) and its checkpoint (ms)",
        "",
        "| fibres | step µs (p50) | checkpoint ms |",
        "|---|---|---|",
        *(
            f"| {size} | {fmt(learner.get(size))} | {fmt(checkpoint.get(size))} |"
            for size in ("64", "256", "1024", "4096")
        ),
        "",
        "## Offline and the emulator",
        "",
        f"Offline calibration: {fmt(bench.get('offline_contacts_per_second'))} contacts/s; "
        "by learner (median of repeats): "
        + ", ".join(
            f"{name} {fmt(rate)}"
            for name, rate in (bench.get("offline_contacts_per_second_by_learner") or {}).items()
        )
        + f". `bellabot compare`: {fmt(bench.get('compare_seconds'))} s. "
        f"Emulator: {fmt(bench.get('emulator_real_time_factor'))}× faster than real time "
        f"(the 500 Hz world step), {fmt(bench.get('emulator_cpu_percent'))} % of a core in the "
        "demo.",
        "",
        "## How the cost grows",
        "",
        *load_scaling(bench),
        "",
    ]
    return "\n".join(lines)


def bounds(bench: Bench) -> list[str]:
    """What limits the latency, in this run's own numbers."""
    floor = bench.get("zenoh_floor_ms") or {}
    pipeline = bench.get("contact_to_command_ms") or {}
    hops = (bench.get("hops") or {}).get("processes")
    if not floor or not pipeline or not hops:
        return []
    per_hop = floor["p50"] / hops
    extra = (pipeline["p50"] - floor["p50"]) / hops
    return [
        "**What bounds it.** A bare relay hop (one process, a message in and one out, on the "
        "same links) "
        f"costs {fmt(per_hop)} ms here, so the floor of these {hops} hops is "
        f"{fmt(floor['p50'])} ms at p50 and {fmt(floor['p99'])} ms at p99. Each service hop "
        "adds about "
        f"{fmt(extra)} ms to that: validating what it receives, its own computation, building "
        "and encoding what it sends, all of it run cold (a contact comes long after the last)."
    ]


def _hop_figures(bench: Bench, statistic: str) -> tuple[str, float]:
    """The service hops' span of a statistic (the hop table), and a bare relay hop's share of
    the floor's."""
    measured = [stats.get(statistic, 0.0) for stats in (bench.get("hops_ms") or {}).values()]
    span = f"{fmt(min(measured))}-{fmt(max(measured))}" if measured else "—"
    hops = _get(bench, "hops", "processes") or 1
    return span, (bench.get("zenoh_floor_ms") or {}).get(statistic, 0.0) / hops


def _why_latency(bench: Bench, row: dict[str, Any]) -> str:
    span, bare = _hop_figures(bench, "p99")
    return (
        f"the service hops' own p99s are {span} ms (the hop table) where a bare relay hop's "
        f"share of the floor's p99 is {fmt(bare)} ms: the service processes, the router "
        "and the emulated board share the two cores, and a hop whose Python work finds both "
        "busy waits for one"
    )


def _why_hop(bench: Bench, row: dict[str, Any]) -> str:
    span, bare = _hop_figures(bench, "p50")
    return (
        f"a bare relay hop costs {fmt(bare)} ms and the service hops {span} ms at p50 (the hop "
        "table); the difference is each service's own work on the message in Python: woken "
        "from zenoh's thread, decoding and validating it, the handler, encoding and putting "
        "the answer"
    )


def _why_p50(bench: Bench, row: dict[str, Any]) -> str:
    floor = bench.get("zenoh_floor_ms") or {}
    hops = _get(bench, "hops", "processes") or 1
    floor_p50 = floor.get("p50", 0.0)
    if floor_p50 >= row["limit"]:
        start = f"the floor alone, {fmt(floor_p50)} ms at p50, is above the target"
    else:
        left = (row["limit"] - floor_p50) / hops
        start = (
            f"the floor takes {fmt(floor_p50)} ms at p50, which leaves {fmt(left)} ms per "
            f"service hop for the {hops} services' own work, and each takes "
            f"{fmt(_get(bench, 'hop_overhead_ms', 'p50'))} ms (above)"
        )
    plain = (_get(bench, "topology", "contact_to_command_ms", "peer") or {}).get("p50")
    shipped = (bench.get("contact_to_command_ms") or {}).get("p50")
    if plain is None or shipped is None:
        return start
    if plain < shipped:
        return (
            f"{start}; peers with no TLS or access control measured {fmt(plain)} ms, so the "
            f"secured links' encryption and access checks at each end take {fmt(shipped - plain)} "
            "ms of it"
        )
    return f"{start}; peers with no TLS or access control measured no faster ({fmt(plain)} ms)"


def _why_loss(bench: Bench, row: dict[str, Any]) -> str:
    stream = bench.get("stream") or {}
    base = (stream.get("points") or [{}])[0]
    return (
        f"of {fmt(stream.get('frames_sent'))} frames sent, {fmt(stream.get('lost'))} never "
        f"reached zenoh and the link dropped {fmt(base.get('link_dropped_chunks'))} chunks: the "
        "service fell behind its serial link at a load far below the sweep's largest (below), "
        "so other load on this machine took its core"
    )


def _why_whiskers_cpu(bench: Bench, row: dict[str, Any]) -> str:
    stream = bench.get("stream") or {}
    bare = stream.get("bare_publisher") or {}
    return (
        f"a bare zenoh publisher of the same {fmt(bare.get('payload_bytes'))}-byte stream at "
        f"{fmt(bare.get('rate_hz'))} Hz alone takes {fmt(bare.get('cpu_percent'))} % of a core "
        "on this machine; the rest is one select and one read of the serial link per 2 ms "
        "frame, the frame's decoding and the detector"
    )


def _why_headroom(bench: Bench, row: dict[str, Any]) -> str:
    points = _get(bench, "stream", "points") or []
    short = [p for p in points if p.get("achieved_rate_hz", 0) < 0.95 * p.get("rate_hz", 0)]
    if not short:
        return (
            f"the sweep's own ends: {fmt(_get(bench, 'stream', 'max_whiskers_zero_loss'))} "
            "whiskers is the frame format's largest count"
        )
    point = short[0]
    return (
        f"the emulated board, not the service: asked for {fmt(point['rate_hz'])} Hz it sent "
        f"{fmt(point['achieved_rate_hz'])} Hz (it shares the bench's process and the 2 cores "
        f"with the router and the service), and the service lost {fmt(point['lost'])} of those "
        f"frames at {fmt(point['whiskers_cpu_percent'])} % of a core; 255 whiskers is the frame "
        "format's largest count"
    )


def _why_step(size: str) -> Why:
    def why(bench: Bench, row: dict[str, Any]) -> str:
        parts = _get(bench, "learner_update_detail", "sizes", size, "parts_p50_us") or {}
        total = sum(parts.values())
        return (
            f"its parts, timed apart: the coarse code {fmt(parts.get('encode'))} µs (one "
            f"math.erf per cell edge, then the outer product), bias {fmt(parts.get('bias'))} µs, "
            f"learning {fmt(parts.get('learn'))} µs, {fmt(total)} µs in all, the rest being the "
            "calls between them; at a few dozen numbers each NumPy call costs about a "
            "microsecond whatever its size"
        )

    return why


def _why_rate(name: str, path: tuple[str, ...]) -> Why:
    def why(bench: Bench, row: dict[str, Any]) -> str:
        spread = _get(bench, *path) or {}
        best = spread.get("max") if row["direction"] == AT_LEAST else spread.get("min")
        if best is None:
            return "no repeats recorded"
        verdict = (
            "the machine's load: the best repeat meets the target"
            if _holds(best, row["direction"], row["limit"])
            else "even the best repeat misses the target"
        )
        return (
            f"{verdict} ({name} ranged {fmt(spread.get('min'))} to {fmt(spread.get('max'))} "
            "over the repeats of this run)"
        )

    return why


# What each of the emulator's threads does, by the name the operating system knows it by.
EMULATOR_THREADS = {
    "sim-world": "the world thread (the 500 Hz step, the board's frames sent from it)",
    "abb-logger": "the ABB logger (100 messages a second, joints by IK while the arm moves)",
    "abb-server": "the ABB server",
    "mjpeg-producer": "the camera's renderer",
    "mjpeg-http": "the camera's stream",
    "link-sensor": "the sensor board's link",
    "link-deap": "the DEAP board's link",
}


def _why_emulator(bench: Bench, row: dict[str, Any]) -> str:
    factor = bench.get("emulator_real_time_factor") or 0.0
    camera = _get(bench, "emulator_detail", "camera") or {}
    frame_ms = (_get(camera, "render_ms", "p50") or 0.0) + (
        _get(camera, "jpeg_encode_ms", "p50") or 0.0
    )
    threads = _get(bench, "emulator_cpu_detail", "threads") or {}
    named = [(name, share) for name, share in threads.items() if name in EMULATOR_THREADS]
    rest = sum(share for name, share in threads.items() if name not in EMULATOR_THREADS)
    by_thread = (
        "by thread (median of the repeats): "
        + ", ".join(f"{EMULATOR_THREADS[name]} {fmt(share)} %" for name, share in named)
        + f", and zenoh's and the process's other threads {fmt(rest)} %; "
        if threads
        else ""
    )
    alone = 100.0 / factor if factor else None
    world = threads.get("sim-world")
    step_hz = _get(bench, "emulator_cpu_detail", "step_hz")
    together = _get(bench, "emulator_cpu_detail", "frames_per_write")
    wake_ups = (
        f"each of its {fmt(step_hz / together)} wake-ups a second (the board's frames written "
        f"{together} at a time)"
        if step_hz and together
        else "each of its wake-ups"
    )
    beside = (
        f" (the demo's world thread took {fmt(world / alone)}× that: beside the step it sends "
        f"the frames and follows the arm, {wake_ups} on two busy cores)"
        if world and alone
        else ""
    )
    return (
        f"{by_thread}the 500 Hz world step measured alone is {fmt(alone)} % of a core (it runs "
        f"{fmt(factor)}× faster than real time){beside}; each camera frame costs "
        f"{fmt(frame_ms)} ms to render and encode, and frames are made whenever the head moves"
    )


def _why_cycle(bench: Bench, row: dict[str, Any]) -> str:
    phases = _get(bench, "cycle", "phases") or {}
    ranked = sorted(phases.items(), key=lambda item: -item[1].get("software_s", 0.0))[:2]
    step = _get(bench, "cycle", "explore_step_mm")
    step_text = f"its {fmt(step)} mm step" if step else "its step"
    why = {
        "capture": "after the camera's frame: its decoding, the ball's detection, the thumbnail "
        "and the learner's update",
        "explore": "its start (the speed set and the start pose asked of the controller), the "
        "pauses between its steps, the contact's detection, its 5 samples included, and the "
        f"stop's way to the arm: open_abb cannot cut a MoveL short, so the arm ends {step_text}",
    }
    move = "the move's command and its reply through the neck and the controller's socket"
    return "the phases that wait on software: " + "; ".join(
        f"{name} {fmt(phase.get('software_s'))} s ({why.get(name, move)})" for name, phase in ranked
    )


# What bounds each target when it is missed, in the run's own figures (keys: targets()'s names).
WHY_MISSED: dict[str, Why] = {
    "contact → command p99 / zenoh floor p99": _why_latency,
    "each service hop over a bare relay hop (p50)": _why_hop,
    "contact → command p50, shipped topology": _why_p50,
    "stream loss at 500 Hz × 20": _why_loss,
    "whiskers service CPU at 500 Hz × 20": _why_whiskers_cpu,
    "stream headroom": _why_headroom,
    "learner step, 64 fibres": _why_step("64"),
    "learner step, 4096 fibres": _why_step("4096"),
    "offline calibration, paper learner": _why_rate(
        "the paper learner", ("offline_by_learner_detail", "rates", "paper")
    ),
    "offline calibration, geometry learner": _why_rate(
        "the geometry learner", ("offline_by_learner_detail", "rates", "geometry")
    ),
    "`bellabot compare`": _why_rate("compare", ("compare_detail", "seconds")),
    "`bellabot --help` start": _why_rate(
        "`bellabot --help`", ("cli_start_detail", "seconds", "--help")
    ),
    "emulator CPU in the demo": _why_emulator,
    "software share of the behaviour cycle": _why_cycle,
}


def missed(bench: Bench) -> list[str]:
    """One line per missed target: what bounds it, with the measurement that shows it."""
    rows = [row for row in bench.get("targets", []) if row["met"] is False]
    if not rows:
        return []
    lines = ["## What bounds the missed targets", ""]
    for row in rows:
        why = WHY_MISSED.get(row["name"])
        reason = why(bench, row) if why else "not analysed"
        lines.append(f"- **{row['name']}** ({fmt(row['measured'])} {row['unit']}): {reason}.")
    return [*lines, ""]


def load_scaling(bench: Bench) -> list[str]:
    """The measured points for whiskers, fibres and subscribers, each with what they show."""
    lines = ["**Whiskers and rate** (the whiskers service, zero loss or not):", ""]
    lines += ["| whiskers | rate Hz | lost | CPU % |", "|---|---|---|---|"]
    for point in _get(bench, "stream", "points") or []:
        lines.append(
            f"| {point.get('whiskers')} | {fmt(point.get('rate_hz'))} | "
            f"{fmt(point.get('lost'))} | {fmt(point.get('whiskers_cpu_percent'))} |"
        )
    lines += [
        "",
        "The service's cost is per frame (decode, detect, publish) plus a part per whisker "
        "(the frame's size); frames per second dominate, so the rate costs more than the width.",
        "",
        "**Fibres**: the step is two dot products and a rank-one update over the fibres, so it "
        "grows linearly with them; the checkpoint writes every weight and fsyncs, so it grows "
        "with the weights' size plus a fixed fsync cost. Points: the learner table above.",
        "",
        "**Subscribers** on every key of the floor chain (recorders, dashboards):",
        "",
        "| extra subscribers | p50 ms | p99 ms |",
        "|---|---|---|",
    ]
    for point in bench.get("floor_with_subscribers_ms") or []:
        lines.append(
            f"| {int(point['extra_subscribers'])} | {fmt(point['p50'])} | {fmt(point['p99'])} |"
        )
    lines += [
        "",
        "The router sends each sample once per subscribing session, so its work per hop grows "
        "with the subscribers; the publishers' does not.",
    ]
    return lines


def write(bench: Bench, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(bench))

"""The benchmark's Markdown table and PNG plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

STAGES = ("decode", "raster", "encode", "plan", "post", "check", "pack", "send", "control")


def _f(v, nd=2):
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = [
        f"### tiwm-bench {'(quick)' if r['quick'] else ''}",
        "",
        f"CPU: {m['cpu']}, cores used {m['cores_used']}; flags: "
        + ", ".join(k for k, v in m["flags"].items() if v)
        + "; "
        + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v),
        "",
        "**Per tick, variants interleaved on the same scenes (ms)**; the product is **bold**",
        "",
        "| variant | engine | p50 | p90 | p99 | p99.9 | max | speed-up vs torch-full (p50) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, v in r["variants"].items():
        label = f"**{name}**" if name == r.get("product") else name
        lines.append(
            f"| {label} | {v.get('engine', '')} | {_f(v['p50'])} | {_f(v['p90'])} | {_f(v['p99'])} | "
            f"{_f(v['p99.9'])} | {_f(v['max'])} | {_f(v.get('speedup_vs_torch_full_p50'), 1)}x |"
        )
    alone, pair = r.get("product_alone"), r.get("head_to_head")
    if alone and alone.get("n"):
        lines += [
            "",
            f"The product alone, back to back (the goals' tick): p50 {_f(alone['p50'])}, p99 {_f(alone['p99'])} ms. "
            "Among the variants each runs with its weights pushed out of the caches by the others.",
        ]
    if pair:
        lines.append(
            "Head to head with bare OpenVINO, the two alone and interleaved: "
            + ", ".join(f"{k} p50 {_f(v['p50'])} ms" for k, v in pair.items())
            + "."
        )
    cad = r.get("product_at_10hz")
    if cad and cad.get("n"):
        lines += [
            "",
            f"The product alone at the runtime's cadence (one tick every 100 ms, cores idle between): "
            f"p50 {_f(cad['p50'])}, p99 {_f(cad['p99'])} ms, against "
            f"{_f((alone or r['variants'][r['product']])['p50'])} ms back to back.",
        ]
    e = r["efficiency"]
    lines += [
        "",
        "**Encoder efficiency against a large MatMul on the same cores** (ONNX Runtime's MLAS, "
        f"int8 U8S8 {e['int8_matmul_gmacs']:.0f} GMAC/s, fp32 {e['fp32_matmul_gmacs']:.0f} GMAC/s)",
        "",
        "| encoder | p50 ms | GMAC/s | share of the MatMul of its type | x its floor |",
        "|---|---|---|---|---|",
    ]
    for k, v in e["encoders"].items():
        lines.append(f"| {k} | {_f(v['p50_ms'])} | {_f(v['gmacs'], 0)} | {v['efficiency']:.0%} | {_f(v['vs_floor'])} |")
    lines.append(
        f"\nEncoder: {e['encoder_gmac_per_frame']:.2f} GMAC per frame; its floor at those peaks "
        f"{_f(e['encoder_floor_int8_ms'])} ms int8, {_f(e['encoder_floor_fp32_ms'])} ms fp32."
    )
    st = r.get("startup")
    if st:
        lines += [
            "",
            "**Start-up of the product's engine** (OpenVINO EP, both graphs): "
            + "; ".join(
                f"{k} cache {v['sessions_s']:.2f} s to build, first tick {v['first_tick_s'] * 1e3:.0f} ms"
                for k, v in st.items()
            ),
        ]
    ra = r.get("raster")
    if ra:
        lines += [
            "",
            f"**Rasterizer, one core** ({ra['agents']} agents, {ra['map_polygons']} map polygons drawn once in "
            f"{ra['map_draw_once_ms']:.0f} ms, route): p50 {ra['p50']:.2f} ms, p99 {ra['p99']:.2f} ms, "
            f"max {ra['max']:.2f} ms per frame.",
        ]
    if "end_to_end" in r:
        main = r["end_to_end"]["main"]
        lines += [
            "",
            f"**Runtime process end to end (int8, default engine, 10 Hz, 64 agents, 300 map polygons, "
            f"{main['plans_received']} plans)**",
            "",
            "| stage | p50 | p90 | p99 | p99.9 | max |",
            "|---|---|---|---|---|---|",
        ]
        for s in STAGES:
            v = main["stages_ms"].get(s, {})
            if v.get("n"):
                label = "control (sender thread, each 100 ms: sample + gate + pack)" if s == "control" else s
                lines.append(
                    f"| {label} | {_f(v['p50'])} | {_f(v['p90'])} | {_f(v['p99'])} | {_f(v['p99.9'])} | "
                    f"{_f(v['max'])} |"
                )
        for label, key in (
            ("arrival to plan ready", "runtime_latency_ms"),
            ("compute path: Zenoh put to last frame handed to the CAN driver", "compute_path_ms"),
            ("Zenoh put to the first control target from the plan", "control_path_ms"),
            ("Zenoh put to last CAN frame received (other process, udp_multicast)", "end_to_end_ms"),
        ):
            v = main.get(key, {})
            if v.get("n"):
                lines.append(
                    f"| **{label}** | {_f(v['p50'])} | {_f(v['p90'])} | {_f(v['p99'])} | {_f(v['p99.9'])} | "
                    f"{_f(v['max'])} |"
                )
        lines += ["", "**Bus time of one plan**, which a real bus adds to the compute path (tiwm.io.can.load):"]
        for name, run in (("classic", main), ("CAN FD", r["end_to_end"].get("main-fd"))):
            if run and "bus_time_ms" in run:
                b = run["bus_time_ms"]
                rate = "500 kbit/s arbitration, 2 Mbit/s data" if run.get("fd") else "500 kbit/s"
                cp = run["compute_path_ms"]
                lines.append(
                    f"- {name} ({rate}): {b['frames']} frames, {b['min_ms']:.1f} ms unstuffed to {b['max_ms']:.1f} ms "
                    f"with worst-case stuffing; compute path p50 / p99 {_f(cp.get('p50'))} / {_f(cp.get('p99'))} ms "
                    f"over {cp.get('n', 0)} plans, so the last frame is on a real bus by p50 "
                    f"{_f((cp.get('p50') or 0) + b['min_ms'])}-{_f((cp.get('p50') or 0) + b['max_ms'])} ms."
                )
        lines += [
            "",
            f"Deadline misses: {main['deadline_misses']} of {main['planned']} against "
            f"{main['budget_ms']:g} ms; peak RSS {main['peak_rss_mb']:.0f} MB; "
            f"harness CPU {main.get('harness_cpu_ms_per_tick', 0):.1f} ms per tick (the scene publisher and the "
            "CAN receiver, on the same 2 cores); "
            f"CPU {main['cpu_ms_per_tick']:.1f} ms per tick ("
            + ", ".join(f"{k} {v:.1f}" for k, v in main.get("cpu_ms_per_tick_by_thread", {}).items() if v >= 0.05)
            + f"); CAN errors {main['can_errors'] or 'none'}.",
        ]
        rt = r["end_to_end"].get("main-realtime")
        if rt:
            lines += [
                "",
                "**With real-time scheduling** (`--realtime 50`: SCHED_FIFO for the loop, inference and CAN "
                f"threads; same run): end to end p50 / p99 / max {_f(rt['end_to_end_ms'].get('p50'))} / "
                f"{_f(rt['end_to_end_ms'].get('p99'))} / {_f(rt['end_to_end_ms'].get('max'))} ms, arrival to "
                f"plan ready {_f(rt['runtime_latency_ms'].get('p50'))} / {_f(rt['runtime_latency_ms'].get('p99'))} / "
                f"{_f(rt['runtime_latency_ms'].get('max'))} ms (the default scheduler: "
                f"{_f(main['end_to_end_ms'].get('p50'))} / {_f(main['end_to_end_ms'].get('p99'))} / "
                f"{_f(main['end_to_end_ms'].get('max'))} and {_f(main['runtime_latency_ms'].get('p50'))} / "
                f"{_f(main['runtime_latency_ms'].get('p99'))} / {_f(main['runtime_latency_ms'].get('max'))} ms).",
            ]
        cpu, spin = r["end_to_end"].get("main-cpu"), r["end_to_end"].get("main-cpu-spin")
        if cpu and spin:
            lines += [
                "",
                "**The same run on ONNX Runtime's CPU EP** (`--engine cpu`), without and with spinning: "
                f"end to end p50 / p99 {_f(cpu['end_to_end_ms'].get('p50'))} / {_f(cpu['end_to_end_ms'].get('p99'))} "
                f"ms and {_f(spin['end_to_end_ms'].get('p50'))} / {_f(spin['end_to_end_ms'].get('p99'))} ms "
                f"(default engine {_f(main['end_to_end_ms'].get('p50'))} / {_f(main['end_to_end_ms'].get('p99'))} "
                f"ms); CPU {cpu['cpu_ms_per_tick']:.1f} and {spin['cpu_ms_per_tick']:.1f} ms per tick "
                f"({main['cpu_ms_per_tick']:.1f} on the default engine).",
            ]
        viewed = r["end_to_end"].get("main-viewer")
        if viewed:
            lines += [
                "",
                "**With tiwm-view attached** (a Foxglove server and one client subscribed to every channel; same "
                f"run): end to end p50 / p99 {_f(viewed['end_to_end_ms'].get('p50'))} / "
                f"{_f(viewed['end_to_end_ms'].get('p99'))} ms (without: {_f(main['end_to_end_ms'].get('p50'))} / "
                f"{_f(main['end_to_end_ms'].get('p99'))}); runtime CPU {viewed['cpu_ms_per_tick']:.1f} ms per tick "
                f"(without: {main['cpu_ms_per_tick']:.1f}); the viewer's own CPU "
                f"{viewed['viewer_cpu_ms_per_tick']:.1f} ms per tick.",
            ]
        outage = r["end_to_end"].get("can-outage")
        if outage:
            c = outage["counters"]
            lines += [
                "",
                f"**CAN bus refusing every frame for the middle third** (multicast route removed; "
                f"{c['can_frames_failed']} frames refused, {c['plans_failed']} plans failed, "
                f"{c['can_reopens']} reopens): the loop's arrival-to-plan-ready time by phase (ms)",
                "",
                "| phase | scenes | plans | received on CAN | p50 | p99 | max | late |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for name, v in outage["can_outage_phases"].items():
                t = v["runtime_latency_ms"]
                lines.append(
                    f"| {name} | {v['scenes']} | {v['plans']} | {v['plans_received']} | {_f(t.get('p50'))} | "
                    f"{_f(t.get('p99'))} | {_f(t.get('max'))} | {v['late']} |"
                )
        sc = r.get("scaling", {})
        if any(len(v) > 1 for v in sc.values()):
            lines += [
                "",
                "**Scaling: end-to-end p50 / p99 (ms)**",
                "",
                "| dimension | value | p50 | p99 |",
                "|---|---|---|---|",
            ]
            for dim, vals in sc.items():
                for x, v in vals.items():
                    lines.append(f"| {dim} | {x} | {_f(v.get('p50'))} | {_f(v.get('p99'))} |")
        if "soak" in r["end_to_end"]:
            lines += soak_markdown(r["end_to_end"]["soak"])
    if "goals" in r:
        lines += ["", "**Goals**", "", "| goal | target | measured | |", "|---|---|---|---|"]
        for k, g in r["goals"].items():
            verdict = "met" if g["met"] else f"MISSED by {_f(g['distance'])}"
            lines.append(f"| {k} | {g['target']} | {_f(g['value'])} | {verdict} |")
        loop = r["goals"].get("in_loop_inference_vs_alone_p50", {})
        if loop.get("vs_alone_at_10hz"):
            lines += [
                "",
                f"In-loop encode + plan p50 {_f(loop['in_loop_p50_ms'])} ms: {_f(loop['value'])}x the engine "
                f"alone back to back ({_f(loop['alone_p50_ms'])} ms), {_f(loop['vs_alone_at_10hz'])}x the engine "
                f"alone at the same 10 Hz cadence ({_f(loop['alone_at_10hz_p50_ms'])} ms).",
            ]
    for k, n in r["notes"].items():
        lines.append(f"- note ({k}): {n}")
    return "\n".join(lines) + "\n"


def soak_markdown(soak: dict) -> list[str]:
    """Summary line (scenes, plans, lost, RSS, p99 of the first and last tenth) and a per-minute table."""
    rss = [v for _, v in soak["rss_mb_over_time"]]
    c = soak["counters"]
    lost = soak["scenes"] - c.get("planned", 0) - c.get("unplanned", 0) - c.get("rejected", 0) - c.get("dropped", 0)
    tenth = max(1, len(soak["per_minute"]) // 10)
    minutes = list(soak["per_minute"].values())
    first = float(np.median([v["p99"] for v in minutes[:tenth]]))
    last = float(np.median([v["p99"] for v in minutes[-tenth:]]))
    lines = [
        "",
        f"**Soak: {soak['seconds'] / 60:g} min at 10 Hz**: {soak['scenes']} scenes, "
        f"{c.get('planned', 0)} plans sent, {soak['plans_received']} received in another process, "
        f"{c.get('unplanned', 0)} unplanned (warm-up, history gaps, invalid plans), {lost} lost; deadline misses "
        f"{soak['deadline_misses']}; RSS {rss[0]:.1f} -> {rss[-1]:.1f} MB (max {max(rss):.1f}); "
        f"per-minute p99 {first:.1f} ms in the first tenth, {last:.1f} ms in the last.",
        "",
        "| minute | plans | p50 | p99 | max |",
        "|---|---|---|---|---|",
    ]
    for minute, v in soak["per_minute"].items():
        lines.append(f"| {minute} | {v['n']} | {_f(v['p50'])} | {_f(v['p99'])} | {_f(v['max'])} |")
    return lines


def plots(r: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, samples in r["variant_samples_ms"].items():
        x = np.sort(samples)
        ax.plot(x, np.arange(1, len(x) + 1) / len(x), label=f"{name} (p50 {np.median(x):.1f} ms)")
    ax.set_xscale("log")
    ax.set_xlabel("tick latency (ms, log scale)")
    ax.set_ylabel("fraction of ticks")
    ax.set_title("Latency CDF per variant, 2 cores, interleaved")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "latency_cdf.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    if "end_to_end" in r:
        main = r["end_to_end"]["main"]
        fig, ax = plt.subplots(figsize=(8, 3.2))
        left = 0.0
        colors = plt.get_cmap("tab10").colors  # type: ignore[attr-defined]  # a ListedColormap
        for i, s in enumerate(STAGES):
            v = main["stages_ms"].get(s, {}).get("p50", 0.0)
            ax.barh(["runtime tick (p50)"], [v], left=left, color=colors[i], label=f"{s} {v:.2f} ms")
            left += v
        e2e_p50 = main["end_to_end_ms"].get("p50") or 0
        ax.barh(["put to last CAN frame (p50)"], [e2e_p50], color="grey", label=f"end to end {e2e_p50:.2f} ms")
        ax.set_xlabel("ms")
        ax.set_title("Where the milliseconds go (int8 bundle, 10 Hz, 64 agents, 300 polygons)")
        ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.25))
        fig.tight_layout()
        paths.append(out / "stages.png")
        fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
        plt.close(fig)
        sc = r.get("scaling", {})
        if any(len(v) > 1 for v in sc.values()):
            fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
            for ax, (dim, label) in zip(
                axes, (("agents", "agents"), ("map_polygons", "map polygons"), ("rate_hz", "replanning rate (Hz)"))
            ):
                vals = sc.get(dim, {})
                xs = [float(x) for x in vals]
                for q, style in (("p50", "o-"), ("p99", "s--")):
                    ax.plot(xs, [v.get(q, np.nan) for v in vals.values()], style, label=q)
                ax.set_xlabel(label)
                ax.set_ylabel("end to end (ms)")
                ax.grid(True, alpha=0.3)
                ax.legend(fontsize=8)
            fig.suptitle("Scaling of the end-to-end latency (int8 runtime process)")
            fig.tight_layout()
            paths.append(out / "scaling.png")
            fig.savefig(paths[-1], dpi=120)
            plt.close(fig)
    return paths

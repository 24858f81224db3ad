"""``dualgrasp info REC``: what a recording holds and the grasp timeline it yields."""

from __future__ import annotations

import json

import numpy as np

from ..readers import read_recording
from ._common import add_quiet


def register(sub) -> None:
    p = sub.add_parser(
        "info",
        help="summary of a recording: duration, rate, diodes by role, gaps, object markers, FSR channels, grasps detected",
        description="Print a summary of a recording (HDF5, C3D, Qualisys TSV, CSV, XDF — chosen by extension): "
        "duration and rate, the diodes found per hand and role with their gaps, the markers on the object (the "
        "layout's [object] section) with theirs, the FSR channels with their "
        "contact thresholds, and the grasp timeline (or why it cannot be built).",
    )
    p.add_argument("recording", metavar="REC", help="recording file")
    p.add_argument("--layout", metavar="LAYOUT.toml", help="marker/FSR name mapping for the file")
    p.add_argument("--condition", action="store_true",
                   help="also run track conditioning and show what the outlier gate and the gap filling did")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the text summary")
    p.add_argument("--grasps", metavar="GRASPS.csv",
                   help="also show the timeline of a grasps file (CSV hand,start_s,end_s,fingers; docs/formats.md)")
    add_quiet(p)
    p.set_defaults(func=run)


def _gap_stats(visible: np.ndarray, rate: float) -> tuple[int, float]:
    from ..condition import gap_runs

    s, e, inner = gap_runs(visible)
    n = int(inner.sum())
    longest = float((e[inner] - s[inner]).max() / rate) if n else 0.0
    return n, longest


def _num(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def _timeline_dict(rec, timeline) -> dict:
    """A timeline's grasps, two-hand states, held time [s] and problems, as ``dualgrasp info`` shows them."""
    rate = rec.rate
    return {
        "grasps": [{"id": g.index, "hand": g.hand_name, "start": g.start, "end": g.end,
                    "t_start": float(rec.t[g.start]), "t_end": float(rec.t[g.end - 1] + 1 / rate),
                    "fingers": list(g.fingers)} for g in timeline.grasps],
        "two_hand": [{"first": o.first, "second": o.second, "start": o.start, "end": o.end,
                      "duration_s": (o.end - o.start) / rate} for o in timeline.overlaps],
        "held_s": float(timeline.held.sum() / rate),
        "problems": list(timeline.problems),
    }


def _file_timeline(rec, grasps: str, fsr_timeline) -> dict:
    """``--grasps``: the timeline from the file (or why it cannot be built), with its source, and how the FSR
    timeline's grasps match it (same hand, overlapping; mean boundary difference in seconds)."""
    from types import SimpleNamespace

    from ..errors import DualgraspError
    from ..timeline import grasp_boundary_error_s, match_grasps
    from ..timeline_file import timeline_from_grasps

    try:
        tl = timeline_from_grasps(rec, grasps)
    except DualgraspError as exc:
        return {"source": str(grasps), "error": str(exc)}
    out = {"source": str(grasps), **_timeline_dict(rec, tl), "against_fsr": None}
    if fsr_timeline is not None:
        ref = SimpleNamespace(contact=tl.contacts, grasps=tl.grasps, t=rec.t)  # the file's grasps as the reference
        m = match_grasps(fsr_timeline, ref)
        out["against_fsr"] = {"matched": len(m.pairs), "fsr_grasps": len(fsr_timeline.grasps),
                              "boundary_error_s": _num(grasp_boundary_error_s(fsr_timeline, ref))}
    return out


def _kinematic_timeline(rec, conditioned, fsr_timeline) -> dict:
    """The timeline from the diodes alone (or why it cannot be built), on the conditioned tracks, each grasp
    with its confidence, and how it agrees with the FSR timeline where there is one (the FSR grasps as the
    reference: same hand, overlapping; F1 of the grasps, mean boundary difference in seconds)."""
    from types import SimpleNamespace

    from ..errors import DualgraspError
    from ..timeline import grasp_boundary_error_s, match_grasps
    from ..timeline_kinematic import kinematic_timeline

    try:
        if conditioned is None:
            from ..condition import condition_recording

            conditioned, _ = condition_recording(rec)
        tl = kinematic_timeline(conditioned)
    except DualgraspError as exc:
        return {"source": "kinematic", "error": str(exc)}
    out = {"source": "kinematic", **_timeline_dict(rec, tl), "against_fsr": None}
    for g, d in zip(tl.grasps, out["grasps"]):
        d["confidence"] = g.confidence
    if fsr_timeline is not None:
        ref = SimpleNamespace(contact=fsr_timeline.contacts, grasps=fsr_timeline.grasps, t=rec.t)
        m = match_grasps(tl, ref)
        n = len(fsr_timeline.grasps) + len(tl.grasps)
        out["against_fsr"] = {"matched": len(m.pairs), "fsr_grasps": len(fsr_timeline.grasps),
                              "kinematic_grasps": len(tl.grasps), "f1": 2 * len(m.pairs) / n if n else None,
                              "boundary_error_s": _num(grasp_boundary_error_s(tl, ref))}
    return out


def _object_markers(rec) -> list[dict] | None:
    """The markers fixed on the object (the layout's ``[object]`` names), each with how often it is seen and
    its gaps; ``None`` when the recording has none."""
    if rec.object_markers is None:
        return None
    out = []
    for j, name in enumerate(rec.layout.object_marker_names()):
        v = np.isfinite(rec.object_markers[:, j, 0])
        n, longest = _gap_stats(v, rec.rate)
        out.append({"name": name, "seen_fraction": float(v.mean()), "gaps": n, "longest_gap_s": longest})
    return out


def summarise(rec, condition: bool = False, grasps: str | None = None, kinematic: bool = True) -> dict:
    """The facts ``dualgrasp info`` prints, as a JSON-able dict (``kinematic``: also the timeline from the
    diodes alone, which conditions the tracks first)."""
    from ..errors import DualgraspError
    from ..layout import DIODE_ROLES, FINGERS, HAND_PREFIX, HANDS
    from ..timeline import build_timeline, contact_thresholds, detect_contacts

    rate = rec.rate
    dt = np.diff(rec.t)
    out: dict = {
        "source": rec.meta.get("source", ""),
        "generator": rec.meta.get("generator", ""),
        "frames": rec.n_frames,
        "duration_s": rec.duration,
        "rate_hz": rate,
        "frame_interval_jitter_s": float(dt.max() - dt.min()),
        "layout": rec.layout.name,
        "ground_truth": None,
        "calibration_session": None,
    }
    if rec.truth is not None:
        out["ground_truth"] = {"object": rec.truth.object_name, "grasps": len(rec.truth.grasps)}
    if rec.calibration is not None:
        c = rec.calibration
        out["calibration_session"] = {"frames": int(c.t.size), "plane": None if c.plane is None else c.plane.tolist(),
                                      "fsr": c.fsr is not None}
    vis = rec.visible
    diodes = []
    for h in range(2):
        for r, role in enumerate(DIODE_ROLES):
            v = vis[:, h, r]
            names = rec.layout.markers[h][r]
            n, longest = _gap_stats(v, rate)
            diodes.append({"hand": HANDS[h], "role": role, "name": names[0] if names else f"{HAND_PREFIX[h]}_{role}",
                           "seen_fraction": float(v.mean()), "gaps": n, "longest_gap_s": longest})
    out["diodes"] = diodes
    out["object_markers"] = _object_markers(rec)
    fsr = []
    timeline = None
    if rec.fsr is None:
        out["fsr"] = None
        out["timeline"] = {"error": "the recording has no FSR channels: no contacts, no grasps (give them with --grasps GRASPS.csv)"}
        out["contacts"] = None
    else:
        th = contact_thresholds(rec)
        contacts = detect_contacts(rec, thresholds=th)
        from .._arrays import runs
        from .._fsr_state import fsr_stuck
        from ..timeline_fsr import channel_name

        for h in range(2):
            for f, finger in enumerate(FINGERS):
                x = rec.fsr[:, h, f]
                s, _ = runs(contacts[:, h, f])
                fsr.append({"hand": HANDS[h], "finger": finger, "name": channel_name(rec.layout, h, f),
                            "min": float(x.min()), "max": float(x.max()), "off": _num(th.off[h, f]),
                            "on": _num(th.on[h, f]), "contacts": int(s.size),
                            "contact_fraction": float(contacts[:, h, f].mean()),
                            "stuck": fsr_stuck(x, rec.fsr)})
        out["fsr"] = fsr
        out["fsr_notes"] = list(th.notes)
        try:
            timeline = build_timeline(rec, contacts)
        except DualgraspError as exc:
            out["timeline"] = {"error": str(exc)}
        else:
            out["timeline"] = _timeline_dict(rec, timeline)
    if grasps is not None:
        out["timeline_file"] = _file_timeline(rec, grasps, timeline)
    conditioned = rep = None
    if condition:
        from ..condition import condition_recording

        conditioned, rep = condition_recording(rec)
    if kinematic:
        out["timeline_kinematic"] = _kinematic_timeline(rec, conditioned, timeline)
    if condition and rep is not None:
        out["conditioning"] = {"summary": rep.summary(), "rejected": rep.n_rejected, "filled": rep.n_filled,
                               "noise_m": rep.noise_m, "seconds": rep.seconds}
    return out


def _print(s: dict) -> None:
    from ..layout import DIODE_ROLES

    def ms(x):
        return f"{1e3 * x:.0f} ms" if x < 1 else f"{x:.2f} s"

    print(f"recording   {s['source'] or '?'}" + (f"  ({s['generator']})" if s["generator"] else ""))
    print(f"frames      {s['frames']}, {s['duration_s']:.3f} s at {s['rate_hz']:.2f} Hz"
          + (f" (frame interval varies by {1e3 * s['frame_interval_jitter_s']:.2f} ms)"
             if s["frame_interval_jitter_s"] > 0.01 / s["rate_hz"] else ""))
    print(f"layout      {s['layout']}")
    gt = s["ground_truth"]
    print(f"truth       {'object ' + gt['object'] + ', ' + str(gt['grasps']) + ' true grasps' if gt else 'none'}")
    cs = s["calibration_session"]
    print("calibration " + (f"table-touch session, {cs['frames']} frames, plane "
                            f"{'given' if cs['plane'] else 'not given'}" if cs else "none (default offsets)"))
    print()
    by = {(d["hand"], d["role"]): d for d in s["diodes"]}
    w = max([10] + [len(d["name"]) + 1 for d in s["diodes"]])  # marker names in full
    print("diodes      " + "    ".join(f"{h:<{w + 24}}" for h in ("left hand", "right hand")).rstrip())
    print("            " + "    ".join(f"{'name':<{w}}{'seen':>7}{'gaps':>6}{'longest':>11}" for _ in range(2)))
    for role in DIODE_ROLES:
        cells = []
        for hand in ("left", "right"):
            d = by[(hand, role)]
            if d["seen_fraction"] == 0:
                cells.append(f"{d['name']:<{w}}{'never seen':>24}")
            else:
                cells.append(f"{d['name']:<{w}}{100 * d['seen_fraction']:>6.1f}%{d['gaps']:>6}"
                             f"{ms(d['longest_gap_s']) if d['gaps'] else '-':>11}")
        print(f"  {role:<10}" + "    ".join(cells))
    print()
    om = s.get("object_markers")
    if om:
        print(f"object      {len(om)} markers on the object")
        for d in om:
            seen = "never seen" if d["seen_fraction"] == 0 else (
                f"{100 * d['seen_fraction']:.1f}% seen, {d['gaps']} gaps"
                + (f", longest {ms(d['longest_gap_s'])}" if d["gaps"] else ""))
            print(f"  {d['name']:<{w}}{seen}")
        print()
    if s["fsr"] is None:
        print("FSR         none")
    else:
        print(f"{'FSR':<15}{'channel':<17}{'range':<22}{'off / on thresholds':<24}{'contacts':>8}{'in contact':>12}")
        for c in s["fsr"]:
            th = "never touches" if c["on"] is None else f"{c['off']:.4g} / {c['on']:.4g}"
            if c.get("stuck"):  # "is stuck high (reads ...)" -> "stuck high"
                th = c["stuck"].split(" (")[0].removeprefix("is ")
            rng = f"[{c['min']:.4g}, {c['max']:.4g}]"
            print(f"  {c['hand']:<6}{c['finger']:<7}{c['name'][:16]:<17}{rng:<22}{th:<24}{c['contacts']:>8}"
                  f"{100 * c['contact_fraction']:>11.1f}%")
        for n in s.get("fsr_notes", []):
            print(f"  note: {n}")
    print()
    _print_timeline("timeline   ", s["timeline"], ms)
    if "timeline_kinematic" in s:
        print()
        _print_kinematic(s["timeline_kinematic"], ms)
    if "timeline_file" in s:
        print()
        _print_timeline(f"timeline from {s['timeline_file']['source']}:", s["timeline_file"], ms)
        vs = s["timeline_file"].get("against_fsr")
        if vs:
            err = vs["boundary_error_s"]
            print(f"  against the FSR timeline: {vs['matched']} of its {vs['fsr_grasps']} grasps match one of the "
                  f"file's (same hand, overlapping)" + ("" if err is None else f", boundaries {ms(err)} apart on average"))
    if "conditioning" in s:
        print()
        print(f"conditioning {s['conditioning']['summary']} ({s['conditioning']['seconds']:.2f} s)")


def _print_kinematic(tl: dict, ms) -> None:
    """The kinematic timeline's section: the grasps with their confidence, and the agreement with the FSR one."""
    _print_timeline("kinematic timeline (from the markers' motion: the gloves', and the object's where present):", tl, ms)
    if "error" in tl:
        return
    conf = [g["confidence"] for g in tl["grasps"]]
    if conf:
        print("  confidence " + " ".join(f"G{g['id']}={g['confidence']:.2f}" for g in tl["grasps"]))
    vs = tl.get("against_fsr")
    if vs:
        err = vs["boundary_error_s"]
        print(f"  against the FSR timeline: {vs['matched']} of its {vs['fsr_grasps']} grasps match one of the "
              f"{vs['kinematic_grasps']} kinematic ones (same hand, overlapping; F1 {vs['f1']:.2f})"
              + ("" if err is None else f", boundaries {ms(err)} apart on average"))


def _print_timeline(label: str, tl: dict, ms) -> None:
    if "error" in tl:
        print(f"{label} cannot be built: {tl['error']}")
    else:
        print(f"{label} {len(tl['grasps'])} grasps, {len(tl['two_hand'])} two-hand states, object held {tl['held_s']:.2f} s")
        for g in tl["grasps"]:
            print(f"  G{g['id']:<3} {g['hand']:<6} t={g['t_start']:8.3f}-{g['t_end']:8.3f} s  frames {g['start']}-{g['end']}"
                  f"  {','.join(g['fingers'])}")
        for o in tl["two_hand"]:
            print(f"  G{o['first']}^G{o['second']:<3}     frames {o['start']}-{o['end']} ({ms(o['duration_s'])})")
        for pr in tl["problems"]:
            print(f"  problem: {pr}")


def run(args) -> int:
    rec = read_recording(args.recording, args.layout)
    s = summarise(rec, condition=args.condition, grasps=args.grasps)
    if not s["source"]:
        s["source"] = str(args.recording)
    if args.json:
        print(json.dumps(s, indent=None, default=float))
    else:
        _print(s)
    return 0

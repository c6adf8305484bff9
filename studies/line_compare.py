"""Per-target comparison of the line simulator and the link (issue 15: "every pick the line
simulator would make is made").

Both run the same stream through the same runtime, so a lump has the same tracker target id
(the TARGETS.csv id) in both: the line simulator's picks (:func:`studies.line.run_line`) and the
controller-sim's (its ``--picks`` file, ``target`` = the message's ``lump``) can be compared
target by target. For every target the line simulator picked and the link did not, this says
why, from the sorter's ``--log`` (``target``, ``outcome`` and ``expired_in_queue`` events) and
the controller's picks:

* ``sent, missed`` / ``sent, expired at the controller (REASON)`` / ``sent, no outcome`` — it
  reached the controller, which did not pick it;
* ``never sent: passed out of reach in the sorter's queue`` — the sorter queued it but its robot
  was busy until the lump had gone; ``busy with`` then says with what: ``another lump`` (one the
  line simulator did not pick: the two schedules chose differently) or ``a lump both picked``
  (the same lump at another time: the schedules are shifted);
* ``never sent, and did not expire in the sorter's queue`` — e.g. still queued at the end, or
  never a pickable target of the link's sorter.

``first_divergence`` is the first pick (in grasp order) where the two sequences differ: before
it the two robots did the same thing, lump for lump.
"""
from __future__ import annotations

import bisect
import csv
import json
from collections import Counter


def line_sim_picks(result) -> list[dict]:
    """The line simulator's picks (:class:`studies.line.LineResult`) in grasp order:
    ``target``, ``t_dispatch_s``, ``t_grasp_s``, ``outcome``."""
    out = [{"target": int(p.target), "t_dispatch_s": float(p.t_dispatch_s), "t_grasp_s": float(p.t_grasp_s),
            "outcome": o} for p, o in result.picks if o != "cancelled"]
    return sorted(out, key=lambda r: r["t_grasp_s"])


def controller_picks(path) -> list[dict]:
    """The controller-sim's ``--picks`` file (spec §10) in grasp order."""
    with open(path, encoding="utf-8", newline="") as fh:
        rows = [{"target": int(r["target"]), "t_dispatch_s": float(r["t_dispatch_s"]),
                 "t_grasp_s": float(r["t_grasp_s"]), "outcome": r["outcome"]} for r in csv.DictReader(fh)]
    return sorted(rows, key=lambda r: r["t_grasp_s"])


def read_run_log(path) -> dict:
    """From ``sortcal run --log``: targets sent per lump, outcomes per id, lumps that expired in
    the sorter's queue."""
    sent: dict[int, list[int]] = {}
    outcome: dict[int, dict] = {}
    expired_q: set[int] = set()
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            ev = json.loads(line)
            kind = ev.get("event")
            if kind == "target":
                sent.setdefault(int(ev["lump"]), []).append(int(ev["id"]))
            elif kind == "outcome":
                outcome[int(ev["id"])] = ev
            elif kind == "expired_in_queue":
                expired_q.update(int(x) for x in ev["lumps"])
    return {"sent": sent, "outcome": outcome, "expired_in_queue": expired_q}


def compare(sim: list[dict], link: list[dict], run_log: dict, t_end_s: float | None = None,
            listed: int = 40) -> dict:
    """The comparison (see the module's doc). ``sim``, ``link``: picks in grasp order;
    ``t_end_s``: the stream's last frame — the line simulator stops there, the link's sorter
    drains its queue after it (the line runs on): link-only picks grasped later are counted
    apart (``link_after_end``)."""
    sim_ok = {p["target"] for p in sim if p["outcome"] == "success"}
    link_ok = {p["target"] for p in link if p["outcome"] == "success"}
    t_end = float("inf") if t_end_s is None else float(t_end_s)
    after = {p["target"] for p in link if p["outcome"] == "success" and p["t_grasp_s"] > t_end} - sim_ok
    first = None
    for k, (a, b) in enumerate(zip(sim, link, strict=False)):
        if a["target"] != b["target"]:
            first = {"pick": k, "t_s": round(min(a["t_grasp_s"], b["t_grasp_s"]), 3),
                     "line_simulator": a["target"], "link": b["target"],
                     "t_grasp_line_simulator": round(a["t_grasp_s"], 4),
                     "t_grasp_link": round(b["t_grasp_s"], 4)}
            break
    if first is None and len(sim) != len(link):
        k = min(len(sim), len(link))
        first = {"pick": k, "t_s": round((sim if k < len(sim) else link)[k]["t_grasp_s"], 3)}
    starts = [p["t_dispatch_s"] for p in link]
    reasons: Counter = Counter()
    rows = []
    t_sim = {p["target"]: p["t_grasp_s"] for p in sim if p["outcome"] == "success"}
    for tgt in sorted(sim_ok - link_ok, key=lambda t: t_sim[t]):
        t = t_sim[tgt]
        ids = run_log["sent"].get(tgt, [])
        if ids:
            res = [run_log["outcome"].get(i) for i in ids]
            got = [r for r in res if r is not None]
            if not got:
                why = "sent, no outcome"
            elif any(r["result"] == "miss" for r in got):
                why = "sent, missed"
            else:
                r = got[-1]
                why = f"sent, {r['result']} at the controller"
                if r.get("reason"):
                    why += f" ({r['reason']})"
        elif tgt in run_log["expired_in_queue"]:
            j = bisect.bisect_right(starts, t) - 1
            busy = link[j]["target"] if j >= 0 else None
            what = "nothing" if busy is None else "a lump both picked" if busy in sim_ok else "another lump"
            why = f"never sent: passed out of reach in the sorter's queue (robot busy with {what})"
        else:
            why = "never sent, and did not expire in the sorter's queue"
        reasons[why] += 1
        if len(rows) < listed:
            rows.append({"target": tgt, "t_grasp_line_simulator": round(t, 3), "why": why})
    return {"line_simulator_picked": len(sim_ok), "link_picked": len(link_ok), "both": len(sim_ok & link_ok),
            "line_simulator_only": len(sim_ok - link_ok), "link_only": len(link_ok - sim_ok - after),
            "link_after_end": len(after),
            "why_line_simulator_only": dict(reasons.most_common()), "first_divergence": first,
            "line_simulator_only_targets": rows}

"""The line on one machine, in one process: ``sortcal run``'s :class:`runtime.run.LineProcess`
against :mod:`studies.controller_sim` over a real loopback link (TCP or OPC UA), for tests
and ``docs/bench-line.md``.

``python -m studies.bench.line --minutes 60 --transport tcp --fault drop`` prints one JSON
object: counts of both ends, lost reachable targets, duplicate picks, latency percentiles,
speed (stream seconds per wall second).
"""
from __future__ import annotations

import argparse
import json
import logging
import threading
import time

log = logging.getLogger(__name__)

PUSH_PERIOD_S = 0.02            # sortcal run's --push-period-ms default
CONNECT_WAIT_S = 60.0           # generous: an OPC UA session's handshake is seconds of CPU under load

FAULTS = {"none": {}, "drop": {"drop_at_s": 20.0, "drop_for_s": 2.0}, "restart": {"restart_at_s": 20.0},
          "ack-delay": {"ack_delay_s": 0.2}, "duplicate": {"duplicate_p": 0.2}}


def start_controller(cell, transport: str, faults: dict | None = None, pki_dir=None, belt=None,
                     controller_class=None):
    """A controller-sim serving on a free loopback port in a thread: (controller, url, stop,
    thread). ``belt``: (t_s, raw encoder) of the true belt, the controller's own encoder;
    ``controller_class``: a :class:`studies.controller_sim.Controller` subclass (a variant)."""
    from studies.controller_sim import Controller, Faults, serve
    ctl = (controller_class or Controller)(cell, Faults(**(faults or {})), belt=belt)
    stop, ready = threading.Event(), {}
    scheme = "tcp" if transport == "tcp" else "opc.tcp"
    th = threading.Thread(target=serve, args=(ctl, f"{scheme}://127.0.0.1:0"), daemon=True,
                          kwargs={"pki_dir": pki_dir, "stop": stop,
                                  "on_listening": lambda url: ready.setdefault("url", url)})
    th.start()
    from runtime.link.opcua import START_WAIT_S     # (standard library only; so is the TCP server)
    t_end = time.monotonic() + START_WAIT_S + 5.0   # the server itself gives up after START_WAIT_S
    while "url" not in ready and time.monotonic() < t_end and th.is_alive():
        time.sleep(0.01)
    if "url" not in ready:
        stop.set()
        raise RuntimeError(f"the controller-sim ({transport}) was not listening within {START_WAIT_S:.0f} s")
    return ctl, ready["url"], stop, th


def run_line(cal, stream, transport="tcp", faults=None, pki_dir=None, realtime=False,
             link_options=None, fps=7.0, belt=None, encoder="stream", log_path=None, picks_out=None,
             controller_class=None):
    """Run a parsed stream through the sorter and a controller-sim; returns the figures.
    ``belt``: the controller's own encoder (see :func:`start_controller`); ``encoder``: where
    the sorter takes the robot's readings from (``stream``, ``controller`` or ``pushed``);
    ``log_path``: the sorter's JSON-lines log; ``picks_out``: a list that gets the
    controller's picks (its ``--picks`` rows as dicts); ``controller_class``: see
    :func:`start_controller`."""
    from runtime.link import connect
    from runtime.run import LineProcess, StreamSource

    ctl, url, stop, th = start_controller(cal, transport, faults, pki_dir, belt, controller_class)
    conveyor = {"mm_per_count": float(cal.encoder_scale_mm_per_count), "bits": int(cal.encoder_bits),
                "signed": bool(cal.encoder_signed), "belt_dir": [float(x) for x in cal.belt_to_robot[:3, 0]]}
    opts = {"conveyor": conveyor, "wall_clock": bool(realtime), **(link_options or {})}
    if encoder == "pushed":
        opts.setdefault("push_period_s", PUSH_PERIOD_S)
    if pki_dir is not None:
        opts["pki_dir"] = pki_dir
    link = connect(url, **opts)
    if not link.wait_connected(CONNECT_WAIT_S):
        link.close()
        stop.set()
        raise RuntimeError(f"no link to the controller-sim at {url} within {CONNECT_WAIT_S:.0f} s")
    source = StreamSource(stream, fps)
    proc = LineProcess(cal, link, source.class_names, realtime=realtime, status_every_s=1e9,
                       encoder=encoder, log_path=log_path)
    w0 = time.perf_counter()
    st = proc.run(source, fps=fps)
    wall = time.perf_counter() - w0
    link.close()
    stop.set()
    th.join(10)
    if picks_out is not None:
        picks_out.extend(ctl.picks)
    return figures(proc, st, ctl.summary(), wall)


def figures(proc, st, csum, wall):
    lk = st["link"]
    open_ids = proc.link.outbox.open_ids()
    return {"stream_s": st["t_s"], "wall_s": wall, "speed_x": st["t_s"] / wall if wall else None,
            "targets_sent": st["targets"], "success": st["success"], "miss": st["miss"],
            "expired": st["expired"], "expired_unsent": lk["expired_unsent"],
            "expired_in_queue": st["expired_in_queue"],
            "lost_reachable": len(open_ids) + lk["dropped_overflow"], "lost_ids": open_ids[:20],
            "duplicate_picks": csum["duplicate_picks"], "controller": csum, "link": lk,
            "latency_ms_p50": st["latency_ms_p50"], "latency_ms_p99": st["latency_ms_p99"],
            "encoder_readings": st.get("encoder_readings")}


def frame_to_send_cpu_ms(cal, stream, fps=7.0):
    """CPU time (this thread) from a frame's arrival to its target message being handed to the
    link, per target, with a link that writes nothing: the sorter's own cost, free of the
    scheduling delays of a shared machine. Returns the array (ms)."""
    import numpy as np

    from runtime.link.client import SorterEnd
    from runtime.run import LineProcess, StreamSource

    class NullLink(SorterEnd):
        def _transmit(self, msg):
            if msg["type"] == "target":
                self.cpu_ms.append((time.thread_time() - self.c0) * 1e3)
            return True

        def close(self):
            pass

    link = NullLink()
    link.cpu_ms, link.c0 = [], 0.0
    link._connected.set()
    proc = LineProcess(cal, link, stream["class_names"], status_every_s=1e9)
    for fr in StreamSource(stream, fps):
        link.c0 = time.thread_time()
        proc.frame(*fr)
    return np.asarray(link.cpu_ms)


def hour_stream(minutes: float, seed: int = 99, with_belt: bool = False):
    """A simulated stream of about ``minutes`` of production (14,900 lumps ≈ 1 h) as a parsed
    STREAM dict, with its true calibration (and, ``with_belt``, the true belt as (t_s, raw
    encoder) arrays, the controller's own encoder)."""
    import os
    import tempfile

    from runtime.replay import read_stream
    from studies.stream import StreamConfig, simulate_stream, write_stream
    sim = simulate_stream(StreamConfig(lumps=max(20, int(14900 * minutes / 60.0)), seed=seed))
    with tempfile.TemporaryDirectory() as d:
        paths = write_stream(sim, d)
        stream = read_stream(paths["stream"])
        os.remove(paths["stream"])
        if with_belt:
            import numpy as np
            tab = np.genfromtxt(paths["belt"], delimiter=",", names=True)
            return sim["cal"], stream, (tab["t_s"], tab["encoder"].astype(np.int64))
    return sim["cal"], stream


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--transport", choices=("tcp", "opcua"), default="tcp")
    ap.add_argument("--fault", choices=sorted(FAULTS), default="none")
    ap.add_argument("--pki", help="OPC UA certificates (default: generated in a temporary dir)")
    ap.add_argument("--encoder", choices=("stream", "controller"), default="stream",
                    help="the robot's readings: predicted from the stream, or read from the controller")
    ap.add_argument("--cpu-latency", action="store_true",
                    help="only the sorter's CPU time frame → target handed to the link")
    args = ap.parse_args(argv)
    cal, stream, belt = hour_stream(args.minutes, with_belt=True)
    if args.cpu_latency:
        import numpy as np
        ms = frame_to_send_cpu_ms(cal, stream)
        print(json.dumps({"targets": len(ms), **{f"cpu_ms_p{q}": float(np.percentile(ms, q))
                                                  for q in (50, 90, 99)}, "cpu_ms_max": float(ms.max())}))
        return
    pki = args.pki
    if args.transport == "opcua" and pki is None:
        import tempfile

        from runtime.link.certs import make_test_pki
        pki = tempfile.mkdtemp(prefix="sortcal-pki-")
        make_test_pki(pki)
    out = run_line(cal, stream, args.transport, FAULTS[args.fault], pki_dir=pki, belt=belt,
                   encoder=args.encoder)
    out.update(transport=args.transport, fault=args.fault, minutes=args.minutes, encoder=args.encoder)
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()

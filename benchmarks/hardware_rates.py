"""Timing of the hardware paths that can run without hardware.

* VESC: VescVibrator streaming COMM_SET_POS through a real pseudo-terminal to a VESC-side
  responder thread: achieved command rate, interval jitter, and how well the received
  set-points follow the intended sine (RMS error in degrees, at the arrival times).
* Vibrator server: request round trip over loopback TCP, and how long after the PC goes
  silent the watchdog stops the motor.

Writes ``benchmarks/results/hardware_rates.json`` and prints a table.  Run:
``.venv/bin/python benchmarks/hardware_rates.py``.
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

from vibalign.hardware import vesc as V
from vibalign.hardware.remote import RemoteVibrator, VibratorServer

OUT = Path(__file__).parent / "results" / "hardware_rates.json"


class Responder(threading.Thread):
    def __init__(self, fd):
        super().__init__(daemon=True)
        self.fd, self.dec = fd, V.PacketDecoder()
        self.pos: list[tuple[float, float]] = []
        self.halt = threading.Event()

    def run(self):
        while not self.halt.is_set():
            r, _, _ = select.select([self.fd], [], [], 0.05)
            if not r:
                continue
            data = os.read(self.fd, 4096)
            now = time.monotonic()
            for p in self.dec.feed(data):
                if p[0] == V.COMM_SET_POS:
                    self.pos.append((now, struct.unpack(">i", p[1:5])[0] / 1e6))
                elif p[0] == V.COMM_GET_VALUES:
                    os.write(self.fd, V.encode_values(V.VescValues(rpm=100.0)))


def vesc_rate(rate_hz: float, seconds: float = 3.0, f: float = 2.0, amp: float = 10.0):
    master, slave = os.openpty()
    resp = Responder(master)
    resp.start()
    vib = V.VescVibrator(os.ttyname(slave), rate_hz=rate_hz, centre_deg=180.0)
    vib.connect()
    vib.start(frequency_hz=f, amplitude_deg=amp)
    time.sleep(seconds)
    vib.close()
    resp.halt.set()
    resp.join(1)
    os.close(slave)
    os.close(master)
    t = np.array([a for a, _ in resp.pos])
    y = np.array([b for _, b in resp.pos]) - 180.0
    dt = np.diff(t)
    # best-fit sine at the commanded frequency (phase free): how clean the waveform is
    basis = np.column_stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    resid = y - basis @ coef
    return {
        "rate_hz_requested": rate_hz,
        "rate_hz_achieved": float((len(t) - 1) / (t[-1] - t[0])),
        "interval_ms_median": float(np.median(dt) * 1e3),
        "interval_ms_p99": float(np.percentile(dt, 99) * 1e3),
        "amplitude_fit_deg": float(np.hypot(*coef)),
        "waveform_rms_error_deg": float(np.sqrt(np.mean(resid**2))),
        "setpoints": len(t),
    }


class Idle:
    """A vibrator stand-in for the server timings."""

    running = False
    frequency_hz = 0.0
    amplitude_deg = 0.0
    is_connected = True

    def connect(self):
        pass

    def start(self, *, frequency_hz=2.0, amplitude_deg=10.0):
        self.running, self.t_stop = True, None

    def stop(self):
        if self.running:
            self.t_stop = time.monotonic()
        self.running = False


def server_timings(n: int = 300, watchdog_s: float = 0.5):
    vib = Idle()
    srv = VibratorServer(vib, port=0, watchdog_s=watchdog_s).start()
    rv = RemoteVibrator(*srv.address, heartbeat_s=None)
    rv.connect()
    rtt = []
    for _ in range(n):
        t0 = time.perf_counter()
        rv.status()
        rtt.append(time.perf_counter() - t0)
    rv.close()
    trips = []
    for _ in range(3):
        s = socket.create_connection(srv.address)
        s.sendall(b'{"v": 1, "id": 1, "op": "start"}\n')
        s.recv(4096)
        t_silent = time.monotonic()
        while vib.running:
            time.sleep(0.005)
        trips.append(vib.t_stop - t_silent)
        s.close()
        time.sleep(0.1)
    srv.shutdown()
    rtt = np.array(rtt)
    return {
        "requests": n,
        "rtt_ms_median": float(np.median(rtt) * 1e3),
        "rtt_ms_p99": float(np.percentile(rtt, 99) * 1e3),
        "watchdog_s": watchdog_s,
        "watchdog_stop_after_s": [float(x) for x in trips],
    }


def main() -> int:
    res = {"vesc": [vesc_rate(100.0), vesc_rate(200.0)], "server": server_timings()}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(res, indent=2))
    print(f"{'VESC rate req':>14} {'achieved':>9} {'dt med ms':>9} {'dt p99 ms':>9} "
          f"{'amp fit':>8} {'rms err':>8}")  # fmt: skip
    for r in res["vesc"]:
        print(
            f"{r['rate_hz_requested']:14.0f} {r['rate_hz_achieved']:9.1f} "
            f"{r['interval_ms_median']:9.2f} {r['interval_ms_p99']:9.2f} "
            f"{r['amplitude_fit_deg']:8.3f} {r['waveform_rms_error_deg']:8.4f}"
        )
    s = res["server"]
    print(
        f"server: status round trip median {s['rtt_ms_median']:.3f} ms, p99 "
        f"{s['rtt_ms_p99']:.3f} ms over {s['requests']}; watchdog {s['watchdog_s']} s -> "
        "motor stopped after " + ", ".join(f"{x:.3f}" for x in s["watchdog_stop_after_s"]) + " s"
    )
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

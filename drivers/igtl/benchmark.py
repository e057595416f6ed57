"""`needle bench igtl`: an OpenIGTLink image client while its server (PLUS) is down.

A PLUS-like server on 127.0.0.1 streams to the client, then stops for --outage seconds while the
consumer keeps calling read() as a run does; the figure is the process CPU time per wall second in
that outage, for this project's client and for a plain pyigtl OpenIGTLinkClient, measured in the
same run (the ratio is the comparison; absolute CPU shares depend on the machine and its load).
Then the server comes back on the same port and the time to the next frame is measured.
"""
from __future__ import annotations

import argparse
import socket
import time

import numpy as np
import pyigtl

from needle.drivers.igtl.plus_sim import PlusLikeServer
from needle.drivers.us_source.igtl_client import IgtlSourceConfig, OpenIGTLinkSource


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--outage", type=float, default=5.0, metavar="S", help="seconds the server is down")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_share(poll, seconds: float) -> float:
    cpu, start = time.process_time(), time.monotonic()
    while time.monotonic() - start < seconds:
        poll()
    return (time.process_time() - cpu) / (time.monotonic() - start)


def _image(value: int) -> pyigtl.ImageMessage:
    return pyigtl.ImageMessage(np.full((1, 64, 64), value, np.uint8), device_name="Image_Reference")


def run(args) -> dict:
    outage = 1.0 if args.quick else args.outage
    port = _free_port()
    plus = PlusLikeServer(port=port)
    source = OpenIGTLinkSource(IgtlSourceConfig(port=port))
    try:
        plus.wait_for_client()
        plus.server.send_message(_image(1), wait=True)
        source.read(1.0)
        plus.close()
        attempts = source.receiver.attempts
        ours = _cpu_share(lambda: source.read(0.1), outage)
        attempts = source.receiver.attempts - attempts
        plus = PlusLikeServer(port=port)
        back = time.monotonic()
        plus.wait_for_client(timeout=10.0)
        plus.server.send_message(_image(2), wait=True)
        frame = None
        while frame is None and time.monotonic() - back < 10.0:
            frame = source.read(0.1)
        resumed_after = time.monotonic() - back if frame is not None else float("nan")
    finally:
        source.close()
        plus.close()
    port = _free_port()
    plus = PlusLikeServer(port=port)
    plain = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    try:
        plus.wait_for_client()
        plus.close()
        time.sleep(0.2)
        theirs = _cpu_share(lambda: time.sleep(0.1), outage)
        plain_connected = plain.is_connected()
    finally:
        plain.stop()
    return {"outage_s": outage,
            "client": {"cpu_s_per_s": round(ours, 4), "connect_attempts": attempts,
                       "first_frame_after_restart_s": round(resumed_after, 3)},
            "pyigtl_client": {"cpu_s_per_s": round(theirs, 4), "reports_connected": plain_connected},
            "cpu_ratio_pyigtl_to_client": round(theirs / ours, 1) if ours > 0 else None}

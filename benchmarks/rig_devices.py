"""Time of the rig's device I/O per control period, against the digital-twin emulators on this machine.

    python benchmarks/rig_devices.py [--repeats 300] [--transport tcp|pty]

Times one tension-DAQ read of 8 channels (one Modbus RTU request, int32 map) and one winch round (8 position
setpoints on 4 ODrive boards + 8 feedback reads), and prints mean / p95 in ms and the share of the 25 ms period.
Baseline in the same process: a bare round trip of one line through the same kind of port (pyserial on one side,
the emulator's serving thread on the other) with no protocol; the ratio is the cost of the protocol code.
Emulators run in threads of this process, so both sides share the 2 cores and the GIL: a real rig's cost is the
wire time (115200 baud: ~3.3 ms for the 37-byte DAQ reply) plus the client's share measured here.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import serial
from rich.console import Console
from rich.table import Table

from cdpr_ti.config.rig_devices import TensionDaqConfig, Winches
from rig.daq_emulator import DaqEmulator
from rig.modbus_daq import TensionDaq
from rig.odrive import WinchGroup
from rig.odrive_emulator import WinchTwin
from rig.ports import ServedPort
from rig.serial_link import close_port, no_delay

PERIOD = 0.025


def timed(step, repeats: int) -> np.ndarray:
    """Milliseconds of ``repeats`` calls of ``step`` (after 10 warm-up calls)."""
    for _ in range(10):
        step()
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        step()
        times[i] = time.perf_counter() - start
    return times * 1e3


def bare_round_trip(transport: str, repeats: int) -> np.ndarray:
    port = ServedPort(lambda data: data, transport, name="echo")
    link = serial.serial_for_url(port.url, timeout=1.0)
    no_delay(link)

    def step() -> None:
        link.write(b"f 0*118\n")
        link.read_until(b"\n")

    try:
        return timed(step, repeats)
    finally:
        close_port(link)
        port.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--transport", choices=["tcp", "pty"], default="tcp")
    args = parser.parse_args()

    rows = {"bare line round trip (baseline)": bare_round_trip(args.transport, args.repeats)}

    tensions = np.linspace(10.0, 80.0, 8)
    daq_cfg = TensionDaqConfig(scale=0.01, timeout=0.05)
    emulator = DaqEmulator(daq_cfg, lambda: tensions)
    daq = TensionDaq(daq_cfg.model_copy(update={"url": emulator.start(args.transport)}))
    daq.open()
    try:
        rows["DAQ read, 8 channels (1 Modbus request)"] = timed(daq.read, args.repeats)
    finally:
        daq.close()
        emulator.close()

    with WinchTwin(Winches(), args.transport) as twin:
        with WinchGroup(twin.client_config()) as winches:
            winches.enable()
            winches.home()
            d = np.zeros(8)

            def winch_round() -> None:
                d[:] += 1e-5
                winches.command(d)
                winches.feedback()

            rows["winches: 8 setpoints + 8 feedback reads"] = timed(winch_round, args.repeats)
            rows["winches: 8 setpoints only"] = timed(lambda: winches.command(d), args.repeats)

    baseline = rows["bare line round trip (baseline)"].mean()
    table = Table(title=f"rig device I/O against the emulators over {args.transport} ({args.repeats} repeats)")
    for column in ("step", "mean ms", "p95 ms", "share of 25 ms (mean)", "x baseline"):
        table.add_column(column, justify="left" if column == "step" else "right")
    for name, ms in rows.items():
        table.add_row(
            name, f"{ms.mean():.3f}", f"{np.percentile(ms, 95):.3f}", f"{ms.mean() / (PERIOD * 1e3):.1%}",
            f"{ms.mean() / baseline:.1f}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()

"""The official DynamixelSDK's own control cycle, for comparison with `sorter bus bench`: per cycle a GroupSyncWrite
of goal positions (each servo's present position, so nothing moves) and a GroupSyncRead of present positions for
the five servos. Usage: python sdk_cycle.py PORT [CYCLES]. Prints one JSON line like `sorter bus bench --json`.
"""
import json
import sys
import time

from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

IDS = [11, 12, 13, 14, 15]
ADDR_RETURN_DELAY, ADDR_TORQUE, ADDR_GOAL, ADDR_PRESENT = 9, 64, 116, 132


def main(path, cycles):
    port = PortHandler(path)
    assert port.openPort() and port.setBaudRate(1000000)
    ph = PacketHandler(2.0)
    # As `sorter bus bench` does when torque is off: no return delay.
    for i in IDS:
        torque, _, _ = ph.read1ByteTxRx(port, i, ADDR_TORQUE)
        if torque == 0:
            ph.write1ByteTxRx(port, i, ADDR_RETURN_DELAY, 0)
    sr = GroupSyncRead(port, ph, ADDR_PRESENT, 4)
    for i in IDS:
        sr.addParam(i)
    assert sr.txRxPacket() == COMM_SUCCESS
    sw = GroupSyncWrite(port, ph, ADDR_GOAL, 4)
    for i in IDS:
        sw.addParam(i, list(sr.getData(i, ADDR_PRESENT, 4).to_bytes(4, "little")))
    times = []
    failures = 0
    t0 = time.perf_counter()
    for _ in range(cycles):
        t = time.perf_counter()
        sw.txPacket()
        if sr.txRxPacket() != COMM_SUCCESS:
            failures += 1
        times.append((time.perf_counter() - t) * 1e6)
    total = time.perf_counter() - t0
    times.sort()
    pct = lambda p: times[round((len(times) - 1) * p)]
    print(json.dumps({"cycles": cycles, "hz": cycles / total, "failures": failures,
                      "cycle_us": {"p50": pct(0.5), "p99": pct(0.99), "max": times[-1]}}))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 2000)

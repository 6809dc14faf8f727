"""The official ROBOTIS DynamixelSDK (Python) against `sorter bus sim`: it must not tell the simulator from an arm.

Usage: python interop.py PORT. Prints one line per check and exits non-zero on the first failure.
"""
import sys
import time

from dynamixel_sdk import (COMM_SUCCESS, GroupBulkRead, GroupSyncRead, GroupSyncWrite, PacketHandler,
                           PortHandler)

IDS = [11, 12, 13, 14, 15]
JOINTS = IDS[:4]
ADDR_MODEL, ADDR_FIRMWARE, ADDR_RETURN_DELAY = 0, 6, 9
ADDR_TORQUE, ADDR_GOAL, ADDR_MOVING, ADDR_PRESENT = 64, 116, 122, 132
ERRNUM_ACCESS = 7


def check(ok, what):
    print(("ok   " if ok else "FAIL ") + what, flush=True)
    if not ok:
        sys.exit(1)


def main(path):
    port = PortHandler(path)
    check(port.openPort() and port.setBaudRate(1000000), "open %s at 1 Mbps" % path)
    ph = PacketHandler(2.0)

    for i in IDS:
        model, comm, err = ph.ping(port, i)
        check(comm == COMM_SUCCESS and err == 0 and model == 1020, "ping %d: model %s" % (i, model))
    found, comm = ph.broadcastPing(port)
    check(comm == COMM_SUCCESS and sorted(found) == IDS, "broadcast ping finds %s" % sorted(found))

    model, comm, err = ph.read2ByteTxRx(port, 12, ADDR_MODEL)
    check(comm == COMM_SUCCESS and model == 1020, "read2 model number of 12 = %d" % model)
    fw, comm, err = ph.read1ByteTxRx(port, 12, ADDR_FIRMWARE)
    check(comm == COMM_SUCCESS and fw > 0, "read1 firmware of 12 = %d" % fw)

    # EEPROM with torque off: accepted; return delay 0 makes the rest fast.
    for i in IDS:
        comm, err = ph.write1ByteTxRx(port, i, ADDR_RETURN_DELAY, 0)
        check(comm == COMM_SUCCESS and err == 0, "write1 return delay 0 to %d" % i)
    delay, comm, err = ph.read1ByteTxRx(port, 13, ADDR_RETURN_DELAY)
    check(comm == COMM_SUCCESS and delay == 0, "return delay of 13 reads back 0")

    comm, err = ph.write1ByteTxRx(port, 11, ADDR_TORQUE, 1)
    check(comm == COMM_SUCCESS and err == 0, "torque on 11")
    comm, err = ph.write1ByteTxRx(port, 11, ADDR_RETURN_DELAY, 10)
    check(comm == COMM_SUCCESS and err == ERRNUM_ACCESS, "EEPROM write with torque on: access error (%d)" % err)

    comm, err = ph.write4ByteTxRx(port, 11, ADDR_GOAL, 2500)
    check(comm == COMM_SUCCESS and err == 0, "write4 goal position 2500 to 11")
    deadline = time.time() + 3.0
    pos = None
    while time.time() < deadline:
        pos, comm, err = ph.read4ByteTxRx(port, 11, ADDR_PRESENT)
        moving, _, _ = ph.read1ByteTxRx(port, 11, ADDR_MOVING)
        if comm == COMM_SUCCESS and abs(pos - 2500) <= 1 and moving == 0:
            break
        time.sleep(0.01)
    check(abs(pos - 2500) <= 1, "goal position reached: present %s" % pos)

    for i in JOINTS:
        ph.write1ByteTxRx(port, i, ADDR_TORQUE, 1)
    # A new point-to-point goal, not a stream: the sim's safety monitor judges goals < 100 ms apart by their speed.
    time.sleep(0.15)
    sw = GroupSyncWrite(port, ph, ADDR_GOAL, 4)
    goals = {11: 2100, 12: 1900, 13: 2200, 14: 2000}
    for i, g in goals.items():
        check(sw.addParam(i, list(g.to_bytes(4, "little"))), "sync write param %d" % i)
    check(sw.txPacket() == COMM_SUCCESS, "sync write of 4 goals")

    sr = GroupSyncRead(port, ph, ADDR_PRESENT, 4)
    for i in JOINTS:
        sr.addParam(i)
    deadline = time.time() + 3.0
    reads = 0
    present = {}
    while time.time() < deadline:
        if sr.txRxPacket() != COMM_SUCCESS:
            break
        reads += 1
        present = {i: sr.getData(i, ADDR_PRESENT, 4) for i in JOINTS if sr.isAvailable(i, ADDR_PRESENT, 4)}
        if len(present) == 4 and all(abs(present[i] - goals[i]) <= 1 for i in JOINTS):
            break
        time.sleep(0.01)
    check(reads > 0 and len(present) == 4, "sync read of 4 positions (%d reads)" % reads)
    check(all(abs(present.get(i, -1) - goals[i]) <= 1 for i in JOINTS), "sync read sees every goal reached: %s" % present)

    br = GroupBulkRead(port, ph)
    check(br.addParam(11, ADDR_PRESENT, 4) and br.addParam(15, ADDR_MODEL, 2), "bulk read params")
    check(br.txRxPacket() == COMM_SUCCESS, "bulk read")
    check(br.getData(11, ADDR_PRESENT, 4) == goals[11] and br.getData(15, ADDR_MODEL, 2) == 1020,
          "bulk read data: %s, %s" % (br.getData(11, ADDR_PRESENT, 4), br.getData(15, ADDR_MODEL, 2)))

    for i in IDS:
        ph.write1ByteTxRx(port, i, ADDR_TORQUE, 0)
    port.closePort()
    print("interop: all checks passed")


if __name__ == "__main__":
    main(sys.argv[1])

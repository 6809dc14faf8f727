"""A bus of XM430-W350 servos written from the ROBOTIS e-manual (Protocol 2.0 and the XM430-W350 control table),
sharing no code with sorter: its own CRC table, packet parser, byte stuffing and control table. It serves the bus
on a pseudo-terminal, so a client opens it like a serial port, and takes commands on stdin (one per line, one
answer line each) to look at its control table, inject faults and report what it received.

Usage: python3 xm430.py [--ids 11,12,13,14,15] [--model 1020] [--firmware 48] [--bug crc|inst|model]
Prints "port PATH" once the pseudo-terminal is ready.

Commands:
  get ID ADDR LEN        -> "ok HEX"   the bytes of ID's control table
  set ID ADDR HEX        -> "ok"       poke bytes (e.g. a hardware error into 70)
  corrupt N              -> "ok"       flip a bit in each of the next N statuses sent (after their CRC)
  silent ID N            -> "ok"       ID ignores the next N instructions addressed to it
  delay MS N             -> "ok"       each of the next N statuses goes out MS ms late (the bus waits meanwhile)
  log                    -> "ok JSON"  the instructions received since the last `log`, oldest first
  quit

A deliberate bug (--bug) makes the peer wrong on the wire so that a test can show it notices: `crc` sends the CRC
high byte first, `inst` answers with the instruction's code instead of 0x55, `model` sends the model number high
byte first. The moving parts of a servo are not modelled: with torque on, Present Position is Goal Position at once.
"""
import json
import os
import select
import sys
import time
import tty

# --- CRC-16 (e-manual "CRC Calculation": polynomial x^16 + x^15 + x^2 + 1 = 0x8005, initial value 0, MSB first) ---


def _crc_table():
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return table


CRC_TABLE = _crc_table()


def crc16(data):
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


# --- Packets (e-manual "Instruction Packet", "Status Packet", "Packet Process") ---

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
BROADCAST = 0xFE
STATUS = 0x55
PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, CLEAR = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x08, 0x10
SYNC_READ, SYNC_WRITE, BULK_READ, BULK_WRITE = 0x82, 0x83, 0x92, 0x93
RESULT_FAIL, INSTRUCTION_ERROR, CRC_ERROR, DATA_RANGE, DATA_LENGTH, DATA_LIMIT, ACCESS = 1, 2, 3, 4, 5, 6, 7


def stuff(body):
    """After every 0xFF 0xFF 0xFD an extra 0xFD (applied to the instruction and parameters, not the CRC)."""
    out = bytearray()
    run = 0
    for b in body:
        out.append(b)
        if run >= 2 and b == 0xFD:
            out.append(0xFD)
            run = 0
        elif b == 0xFF:
            run += 1
        else:
            run = 0
    return bytes(out)


def unstuff(body):
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF and \
                i + 1 < len(body) and body[i + 1] == 0xFD:
            i += 1
        i += 1
    return bytes(out)


def status_packet(ident, error, params, bug=None, answering=None):
    """A status; with the `inst` bug it carries the code of the instruction it answers (`answering`)."""
    body = stuff(bytes([answering if bug == "inst" else STATUS, error]) + bytes(params))
    length = len(body) + 2
    packet = HEADER + bytes([ident, length & 0xFF, length >> 8]) + body
    crc = crc16(packet)
    tail = [crc >> 8, crc & 0xFF] if bug == "crc" else [crc & 0xFF, crc >> 8]
    return packet + bytes(tail)


def instruction_packet(ident, inst, params):
    body = stuff(bytes([inst]) + bytes(params))
    length = len(body) + 2
    packet = HEADER + bytes([ident, length & 0xFF, length >> 8]) + body
    crc = crc16(packet)
    return packet + bytes([crc & 0xFF, crc >> 8])


def self_check():
    """The e-manual's own example packets, byte for byte: the CRC and the framing are right before serving."""
    examples = [
        (instruction_packet(0x01, PING, []), "FFFFFD0001030001194E"),
        (status_packet(0x01, 0, [0x06, 0x04, 0x26]), "FFFFFD000107005500060426655D"),
        (instruction_packet(0xFE, PING, []), "FFFFFD00FE0300013142"),
        (status_packet(0x02, 0, [0x06, 0x04, 0x26]), "FFFFFD0002070055000604266F6D"),
        (instruction_packet(0x01, READ, [0x84, 0x00, 0x04, 0x00]), "FFFFFD0001070002840004001D15"),
        (status_packet(0x01, 0, [0xA6, 0, 0, 0]), "FFFFFD000108005500A60000008CC0"),
        (instruction_packet(0x01, WRITE, [0x74, 0x00, 0x00, 0x02, 0x00, 0x00]), "FFFFFD0001090003740000020000CA89"),
        (status_packet(0x01, 0, []), "FFFFFD000104005500A10C"),
        (instruction_packet(0xFE, SYNC_READ, [0x84, 0x00, 0x04, 0x00, 0x01, 0x02]),
         "FFFFFD00FE090082840004000102CEFA"),
        (status_packet(0x02, 0, [0x1F, 0x08, 0, 0]), "FFFFFD0002080055001F080000BABE"),
        (instruction_packet(0xFE, SYNC_WRITE, [0x74, 0, 4, 0, 1, 0x96, 0, 0, 0, 2, 0xAA, 0, 0, 0]),
         "FFFFFD00FE11008374000400019600000002AA0000008287"),
        (instruction_packet(0xFE, BULK_READ, [1, 0x90, 0, 2, 0, 2, 0x92, 0, 1, 0]),
         "FFFFFD00FE0D0092019000020002920001001A05"),
        (status_packet(0x01, 0, [0x77, 0x00]), "FFFFFD0001060055007700C369"),
        (status_packet(0x02, 0, [0x24]), "FFFFFD000205005500248BA9"),
    ]
    for got, want in examples:
        if got != bytes.fromhex(want):
            sys.exit("xm430.py: self-check failed: %s instead of the e-manual's %s" % (got.hex(), want))
    for raw, stuffed in [("FFFFFD", "FFFFFDFD"), ("FFFFFDFD", "FFFFFDFDFD"), ("FFFFFFFD00", "FFFFFFFDFD00")]:
        if stuff(bytes.fromhex(raw)) != bytes.fromhex(stuffed) or unstuff(bytes.fromhex(stuffed)) != bytes.fromhex(raw):
            sys.exit("xm430.py: self-check failed: byte stuffing of %s" % raw)


# --- The XM430-W350 control table (e-manual), the part served: address, size, access, area, min, max, default ---
# Ranges are the e-manual's; None means "the range named in the comment" (checked in `check_value`).

EEPROM, RAM = "eeprom", "ram"
R, RW = "r", "rw"
TABLE = [
    # addr size access area   min       max      default  name
    (0, 2, R, EEPROM, 0, 0, 1020, "Model Number"),
    (2, 4, R, EEPROM, 0, 0, 0, "Model Information"),
    (6, 1, R, EEPROM, 0, 0, 48, "Firmware Version"),
    (7, 1, RW, EEPROM, 0, 252, 1, "ID"),
    (8, 1, RW, EEPROM, 0, 7, 1, "Baud Rate"),
    (9, 1, RW, EEPROM, 0, 254, 250, "Return Delay Time"),
    (10, 1, RW, EEPROM, 0, 13, 0, "Drive Mode"),
    (11, 1, RW, EEPROM, 0, 16, 3, "Operating Mode"),
    (12, 1, RW, EEPROM, 0, 255, 255, "Secondary ID"),
    (13, 1, RW, EEPROM, 1, 2, 2, "Protocol Type"),
    (20, 4, RW, EEPROM, -1044479, 1044479, 0, "Homing Offset"),
    (24, 4, RW, EEPROM, 0, 1023, 10, "Moving Threshold"),
    (31, 1, RW, EEPROM, 0, 100, 80, "Temperature Limit"),
    (32, 2, RW, EEPROM, 60, 160, 160, "Max Voltage Limit"),
    (34, 2, RW, EEPROM, 60, 160, 95, "Min Voltage Limit"),
    (36, 2, RW, EEPROM, 0, 885, 885, "PWM Limit"),
    (38, 2, RW, EEPROM, 0, 1193, 1193, "Current Limit"),
    (40, 4, RW, EEPROM, 0, 32767, 32767, "Acceleration Limit"),
    (44, 4, RW, EEPROM, 0, 1023, 350, "Velocity Limit"),
    (48, 4, RW, EEPROM, 0, 4095, 4095, "Max Position Limit"),
    (52, 4, RW, EEPROM, 0, 4095, 0, "Min Position Limit"),
    (63, 1, RW, EEPROM, 0, 255, 52, "Shutdown"),
    (64, 1, RW, RAM, 0, 1, 0, "Torque Enable"),
    (65, 1, RW, RAM, 0, 1, 0, "LED"),
    (68, 1, RW, RAM, 0, 2, 2, "Status Return Level"),
    (69, 1, R, RAM, 0, 1, 0, "Registered Instruction"),
    (70, 1, R, RAM, 0, 255, 0, "Hardware Error Status"),
    (76, 2, RW, RAM, 0, 16383, 1920, "Velocity I Gain"),
    (78, 2, RW, RAM, 0, 16383, 100, "Velocity P Gain"),
    (80, 2, RW, RAM, 0, 16383, 0, "Position D Gain"),
    (82, 2, RW, RAM, 0, 16383, 0, "Position I Gain"),
    (84, 2, RW, RAM, 0, 16383, 800, "Position P Gain"),
    (88, 2, RW, RAM, 0, 16383, 0, "Feedforward 2nd Gain"),
    (90, 2, RW, RAM, 0, 16383, 0, "Feedforward 1st Gain"),
    (98, 1, RW, RAM, 0, 127, 0, "Bus Watchdog"),
    (100, 2, RW, RAM, None, None, 0, "Goal PWM"),          # -PWM Limit .. PWM Limit
    (102, 2, RW, RAM, None, None, 0, "Goal Current"),      # -Current Limit .. Current Limit
    (104, 4, RW, RAM, None, None, 0, "Goal Velocity"),     # -Velocity Limit .. Velocity Limit
    (108, 4, RW, RAM, 0, 32767, 0, "Profile Acceleration"),
    (112, 4, RW, RAM, 0, 32767, 0, "Profile Velocity"),
    (116, 4, RW, RAM, None, None, 2048, "Goal Position"),  # Min .. Max Position Limit (position modes)
    (120, 2, R, RAM, 0, 0, 0, "Realtime Tick"),
    (122, 1, R, RAM, 0, 0, 0, "Moving"),
    (123, 1, R, RAM, 0, 0, 0, "Moving Status"),
    (124, 2, R, RAM, 0, 0, 0, "Present PWM"),
    (126, 2, R, RAM, 0, 0, 0, "Present Current"),
    (128, 4, R, RAM, 0, 0, 0, "Present Velocity"),
    (132, 4, R, RAM, 0, 0, 2048, "Present Position"),
    (136, 4, R, RAM, 0, 0, 0, "Velocity Trajectory"),
    (140, 4, R, RAM, 0, 0, 0, "Position Trajectory"),
    (144, 2, R, RAM, 0, 0, 120, "Present Input Voltage"),
    (146, 1, R, RAM, 0, 0, 40, "Present Temperature"),
]
TABLE_END = 147
SIGNED = {20, 100, 102, 104, 126, 128, 132, 136, 140}
OPERATING_MODES = {0, 1, 3, 4, 5, 16}
BY_ADDR = {entry[0]: entry for entry in TABLE}


def owner(addr):
    """The register holding byte `addr`, or None for an address the table does not define."""
    for entry in TABLE:
        if entry[0] <= addr < entry[0] + entry[1]:
            return entry
    return None


class Servo:
    def __init__(self, ident, model, firmware):
        self.mem = bytearray(TABLE_END)
        for addr, size, _, _, _, _, default, _ in TABLE:
            self.put(addr, size, default)
        self.put(0, 2, model)
        self.put(6, 1, firmware)
        self.put(7, 1, ident)
        self.put(8, 1, 3)  # 1 Mbps, as the arm is set up
        self.silent = 0

    def get(self, addr, size):
        return int.from_bytes(self.mem[addr:addr + size], "little", signed=addr in SIGNED)

    def put(self, addr, size, value):
        self.mem[addr:addr + size] = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")

    @property
    def ident(self):
        return self.mem[7]

    def error_byte(self, code):
        """The status's error field: bit 7 (Alert) while Hardware Error Status is not 0."""
        return code | (0x80 if self.mem[70] else 0)

    def read(self, addr, length):
        if length == 0 or addr + length > TABLE_END:
            return ACCESS, b""
        return 0, bytes(self.mem[addr:addr + length])

    def check_value(self, entry, value):
        addr, size, _, _, lo, hi, _, _ = entry
        if addr == 11:
            return 0 if value in OPERATING_MODES else DATA_RANGE
        if addr == 100:
            lo, hi = -self.get(36, 2), self.get(36, 2)
        elif addr == 102:
            lo, hi = -self.get(38, 2), self.get(38, 2)
        elif addr == 104:
            lo, hi = -self.get(44, 4), self.get(44, 4)
        elif addr == 116:
            if self.mem[11] in (3, 5):  # position and current-based position modes
                if not self.get(52, 4) <= value <= self.get(48, 4):
                    return DATA_LIMIT
            return 0
        return 0 if lo <= value <= hi else DATA_RANGE

    def write(self, addr, data):
        """Writes whole registers only; nothing is written unless all of it can be (e-manual's error numbers)."""
        end = addr + len(data)
        if not data or end > TABLE_END:
            return ACCESS
        updates = []
        at = addr
        while at < end:
            entry = owner(at)
            if entry is None or entry[0] != at:
                return ACCESS if entry is None else DATA_LENGTH
            start, size, access, area = entry[0], entry[1], entry[2], entry[3]
            if at + size > end:
                return DATA_LENGTH
            if access != RW or (area == EEPROM and self.mem[64] == 1):
                return ACCESS
            raw = data[at - addr:at - addr + size]
            value = int.from_bytes(raw, "little", signed=start in SIGNED)
            code = self.check_value(entry, value)
            if code:
                return code
            updates.append((start, size, value))
            at += size
        for start, size, value in updates:
            self.put(start, size, value)
            if start == 64 and value == 1:
                self.put(116, 4, self.get(132, 4))  # enabling torque holds the present position
        if self.mem[64] == 1:
            self.put(132, 4, self.get(116, 4))  # an ideal servo: it is where it was told to be
        return 0

    def reboot(self):
        for addr, size, _, area, _, _, default, _ in TABLE:
            if area == RAM and addr != 132:
                self.put(addr, size, default)


class Bus:
    def __init__(self, ids, model, firmware, bug):
        self.servos = {i: Servo(i, model, firmware) for i in ids}
        self.bug = bug
        self.corrupt = 0
        self.delay = (0.0, 0)
        self.log = []
        self.answering = None

    def status(self, servo, code, params=b""):
        packet = bytearray(status_packet(servo.ident, servo.error_byte(code), params, self.bug, self.answering))
        if self.corrupt > 0:
            self.corrupt -= 1
            packet[8] ^= 0x10  # the error byte (or the first one after LEN): the CRC no longer matches
        # The servo waits its Return Delay Time (2 us units) before answering.
        time.sleep(servo.mem[9] * 2e-6)
        if self.delay[1] > 0:
            self.delay = (self.delay[0], self.delay[1] - 1)
            time.sleep(self.delay[0] / 1000.0)
        return bytes(packet)

    def answers(self, servo, level):
        """Whether `servo` sends a status for an instruction needing Status Return Level `level`."""
        return servo.mem[68] >= level

    def addressed(self, ident):
        servo = self.servos.get(ident)
        if servo is not None and servo.silent > 0:
            servo.silent -= 1
            return None
        return servo

    def handle(self, ident, inst, p, stuffed):
        """The statuses to send for one instruction packet, in order."""
        entry = {"id": ident, "inst": inst, "params": p.hex(), "stuffed": stuffed}
        self.log.append(entry)
        self.answering = inst
        out = []
        if inst in (PING, READ, WRITE, REBOOT, REG_WRITE, ACTION, FACTORY_RESET, CLEAR):
            targets = sorted(self.servos) if ident == BROADCAST else [ident]
            for i in targets:
                servo = self.addressed(i)
                if servo is None:
                    continue
                # Broadcast gets a status only for Ping (e-manual: none for Read and Write).
                reply = self.unicast(servo, inst, p, ident != BROADCAST or inst == PING)
                if reply is not None:
                    out.append(reply)
        elif inst == SYNC_READ:
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            for i in p[4:]:
                servo = self.addressed(i)
                if servo is not None and self.answers(servo, 1):
                    code, data = servo.read(addr, length)
                    out.append(self.status(servo, code, data))
        elif inst == SYNC_WRITE:
            addr, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            for k in range(4, len(p), length + 1):
                servo = self.addressed(p[k])
                if servo is not None:
                    servo.write(addr, p[k + 1:k + 1 + length])
        elif inst == BULK_READ:
            for k in range(0, len(p), 5):
                servo = self.addressed(p[k])
                if servo is not None and self.answers(servo, 1):
                    code, data = servo.read(p[k + 1] | p[k + 2] << 8, p[k + 3] | p[k + 4] << 8)
                    out.append(self.status(servo, code, data))
        elif inst == BULK_WRITE:
            k = 0
            while k + 5 <= len(p):
                length = p[k + 3] | p[k + 4] << 8
                servo = self.addressed(p[k])
                if servo is not None:
                    servo.write(p[k + 1] | p[k + 2] << 8, p[k + 5:k + 5 + length])
                k += 5 + length
        elif ident in self.servos and self.addressed(ident) is not None:
            out.append(self.status(self.servos[ident], INSTRUCTION_ERROR))
        return out

    def unicast(self, servo, inst, p, reply):
        """Carries out one instruction on `servo`; its status if `reply` and its Status Return Level allow one."""
        if inst == PING:
            model = servo.get(0, 2)
            order = [model >> 8, model & 0xFF] if self.bug == "model" else [model & 0xFF, model >> 8]
            return self.status(servo, 0, bytes(order + [servo.mem[6]])) if reply else None
        if inst == READ:
            code, data = servo.read(p[0] | p[1] << 8, p[2] | p[3] << 8) if len(p) == 4 else (DATA_LENGTH, b"")
            return self.status(servo, code, data) if reply and self.answers(servo, 1) else None
        if inst == WRITE:
            code = servo.write(p[0] | p[1] << 8, p[2:]) if len(p) > 2 else DATA_LENGTH
            return self.status(servo, code) if reply and self.answers(servo, 2) else None
        if inst == REBOOT:
            status = self.status(servo, 0) if reply and self.answers(servo, 2) else None
            servo.reboot()
            return status
        # Reg Write, Action, Factory Reset and Clear are not part of this servo.
        return self.status(servo, INSTRUCTION_ERROR) if reply and self.answers(servo, 2) else None

    def crc_error(self, ident):
        servo = self.servos.get(ident)
        if servo is not None and self.answers(servo, 2):
            return [self.status(servo, CRC_ERROR)]
        return []


def packets(buf):
    """Takes whole instruction packets off the front of `buf`: (id, instruction, params, stuffed, crc_ok)."""
    while True:
        start = buf.find(HEADER)
        if start < 0:
            del buf[:max(0, len(buf) - 3)]
            return
        del buf[:start]
        if len(buf) < 7:
            return
        length = buf[5] | buf[6] << 8
        if not 3 <= length <= 1024:
            del buf[:4]
            continue
        if len(buf) < 7 + length:
            return
        packet = bytes(buf[:7 + length])
        del buf[:7 + length]
        crc_ok = crc16(packet[:-2]) == (packet[-2] | packet[-1] << 8)
        body = unstuff(packet[7:-2])
        yield packet[4], body[0], body[1:], len(body) != len(packet) - 9, crc_ok


def command(bus, line):
    words = line.split()
    if not words:
        return "error empty command"
    name, args = words[0], words[1:]
    if name == "get":
        ident, addr, length = map(int, args)
        return "ok " + bytes(bus.servos[ident].mem[addr:addr + length]).hex()
    if name == "set":
        ident, addr = int(args[0]), int(args[1])
        data = bytes.fromhex(args[2])
        bus.servos[ident].mem[addr:addr + len(data)] = data
        return "ok"
    if name == "corrupt":
        bus.corrupt = int(args[0])
        return "ok"
    if name == "delay":
        bus.delay = (float(args[0]), int(args[1]))
        return "ok"
    if name == "silent":
        bus.servos[int(args[0])].silent = int(args[1])
        return "ok"
    if name == "log":
        log, bus.log = bus.log, []
        return "ok " + json.dumps(log)
    return "error unknown command %r" % name


def main():
    args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
    ids = [int(i) for i in args.get("--ids", "11,12,13,14,15").split(",")]
    bug = args.get("--bug")
    self_check()
    bus = Bus(ids, int(args.get("--model", 1020)), int(args.get("--firmware", 48)), bug)
    master, slave = os.openpty()
    tty.setraw(slave)
    print("port " + os.ttyname(slave), flush=True)
    buf = bytearray()
    pending = ""
    while True:
        ready, _, _ = select.select([master, sys.stdin], [], [])
        if master in ready:
            try:
                buf += os.read(master, 4096)
            except OSError:  # the client closed the port
                continue
            for ident, inst, params, stuffed, crc_ok in packets(buf):
                if not crc_ok:
                    bus.log.append({"id": ident, "inst": inst, "crc_error": True})
                    replies = bus.crc_error(ident)
                else:
                    replies = bus.handle(ident, inst, params, stuffed)
                for reply in replies:
                    os.write(master, reply)
        if sys.stdin in ready:
            chunk = os.read(sys.stdin.fileno(), 4096).decode()
            if not chunk:
                return
            pending += chunk
            while "\n" in pending:
                line, pending = pending.split("\n", 1)
                if line.strip() == "quit":
                    return
                print(command(bus, line), flush=True)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""An independent Modbus RTU implementation (PyPI pymodbus) against dynamo's EPick code.

    epick_reference.py client PORT    pymodbus as the master against `dynamo robot emulate
                                      --epick`: activate, read the status, grip, read again,
                                      read an address the gripper lacks; one JSON line each.
    epick_reference.py gripper PORT   pymodbus as the slave (address 9, RTU frames over TCP,
                                      as the UR tool socket carries them): a gripper that
                                      echoes its action request into its status registers
                                      (operational once activated, gPR = rPR, gPO = rPR while
                                      regulating), for dynamo's client to talk to.

The register layout is the EPick manual's (tools/epick/src/registers.rs); pymodbus adds one
to every address in its data blocks, hence the +1 below.
"""

import json
import sys
import time

from pymodbus import FramerType
from pymodbus.client import ModbusTcpClient
from pymodbus.datastore import (
    ModbusSequentialDataBlock,
    ModbusServerContext,
    ModbusSlaveContext,
)
from pymodbus.server import StartTcpServer

SLAVE = 9
ACTION = 0x03E8
STATUS = 0x07D0


def client(port: int) -> None:
    c = ModbusTcpClient("127.0.0.1", port=port, framer=FramerType.RTU, timeout=2)
    if not c.connect():
        sys.exit(f"cannot connect to 127.0.0.1:{port}")

    def status(step: str) -> None:
        r = c.read_input_registers(STATUS, count=3, slave=SLAVE)
        if r.isError():
            sys.exit(f"{step}: {r}")
        print(json.dumps({"step": step, "registers": list(r.registers)}), flush=True)

    def write(step: str, regs: list) -> None:
        r = c.write_registers(ACTION, regs, slave=SLAVE)
        if r.isError():
            sys.exit(f"{step}: {r}")

    write("reset", [0, 0, 0])
    write("activate", [0x0300, 100, 100])  # rACT, advanced; atmosphere
    deadline = time.monotonic() + 3
    while True:
        r = c.read_input_registers(STATUS, count=3, slave=SLAVE)
        if not r.isError() and (r.registers[0] >> 12) & 3 == 3:
            break
        if time.monotonic() > deadline:
            sys.exit("never operational")
        time.sleep(0.01)
    status("activated")
    # Regulate to 40 kPa absolute, held below 90, grip timeout 25.5 s (nothing under the cup).
    write("grip", [0x0B00, 40, (255 << 8) | 90])
    time.sleep(0.05)
    status("gripping")
    time.sleep(0.4)
    status("settled")
    r = c.read_input_registers(0x0100, count=1, slave=SLAVE)
    print(
        json.dumps({"step": "bad_address", "exception": getattr(r, "exception_code", None)}),
        flush=True,
    )
    c.close()


class EchoStatus(ModbusSequentialDataBlock):
    """Status registers computed from the action registers at every read."""

    def __init__(self, action: ModbusSequentialDataBlock):
        super().__init__(STATUS + 1, [0] * 8)
        self.action = action

    def getValues(self, address, count=1):
        a0, a1, a2 = self.action.getValues(ACTION + 1, 3)
        act = a0 >> 8
        activated = act & 1
        regulate = (act >> 3) & 1
        rpr = a1 & 0xFF
        sta = 3 if activated else 0
        status = activated | (act & 0b110) | (regulate << 3) | (sta << 4)
        pressure = rpr if (activated and regulate) else 100
        regs = [status << 8 | (1 if regulate else 0), rpr, pressure << 8] + [0] * 5
        start = address - (STATUS + 1)
        return regs[start : start + count]


def gripper(port: int) -> None:
    action = ModbusSequentialDataBlock(ACTION + 1, [0] * 8)
    store = ModbusSlaveContext(hr=action, ir=EchoStatus(action))
    context = ModbusServerContext(slaves={SLAVE: store}, single=False)
    print(json.dumps({"listening": port}), flush=True)
    StartTcpServer(context=context, address=("127.0.0.1", port), framer=FramerType.RTU)


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("client", "gripper"):
        sys.exit(__doc__)
    {"client": client, "gripper": gripper}[sys.argv[1]](int(sys.argv[2]))

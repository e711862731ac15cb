"""The CiA 402 drive's pure logic, no bus: state machine, CST torque, errors, deadlines, PDO checks."""

from __future__ import annotations

import ast
from pathlib import Path

import canopen
import pytest
from canopen.sdo import SdoAbortedError

from dad_hil.config import Config
from firmware_model.cia402 import objects as obj
from firmware_model.cia402.drive import Cia402Drive
from firmware_model.cia402.pdo import PdoTable
from firmware_model.cia402.statemachine import Command, State, StateMachine, decode_command
from firmware_model.cia402.supervision import CommSupervisor

ROOT = Path(__file__).resolve().parents[1]
S = State


def walk(sm: StateMachine, *controlwords: int) -> State:
    for cw in controlwords:
        sm.write_controlword(cw)
    return sm.state


def test_controlword_commands_decode_as_cia402_table() -> None:
    assert decode_command(0x00) is Command.DISABLE_VOLTAGE
    assert decode_command(0x0D) is Command.DISABLE_VOLTAGE
    assert decode_command(0x02) is Command.QUICK_STOP
    assert decode_command(0x0B) is Command.QUICK_STOP
    assert decode_command(0x06) is Command.SHUTDOWN
    assert decode_command(0x07) is Command.SWITCH_ON
    assert decode_command(0x0F) is Command.ENABLE_OPERATION


def test_state_machine_walk_up_and_down() -> None:
    sm = StateMachine()
    assert sm.state is S.NOT_READY_TO_SWITCH_ON
    assert walk(sm, 0x06) is S.NOT_READY_TO_SWITCH_ON  # commands wait for the self-test
    sm.power_up()
    assert sm.state is S.SWITCH_ON_DISABLED
    assert walk(sm, 0x0F) is S.SWITCH_ON_DISABLED  # no shortcut from SWITCH ON DISABLED
    assert walk(sm, 0x06) is S.READY_TO_SWITCH_ON
    assert walk(sm, 0x07) is S.SWITCHED_ON
    assert walk(sm, 0x0F) is S.OPERATION_ENABLED
    assert walk(sm, 0x0F) is S.OPERATION_ENABLED  # repeated command: no change
    assert walk(sm, 0x07) is S.SWITCHED_ON  # 5 disable operation
    assert walk(sm, 0x0F, 0x06) is S.READY_TO_SWITCH_ON  # 8
    assert walk(sm, 0x0F) is S.OPERATION_ENABLED  # 3 + 4
    assert walk(sm, 0x00) is S.SWITCH_ON_DISABLED  # 9


def test_quick_stop_holds_until_enable_or_disable_voltage() -> None:
    sm = StateMachine()
    sm.power_up()
    assert walk(sm, 0x06, 0x07, 0x0F, 0x02) is S.QUICK_STOP_ACTIVE  # 11
    assert walk(sm, 0x02, 0x06, 0x07) is S.QUICK_STOP_ACTIVE  # option code 6: stays
    assert walk(sm, 0x0F) is S.OPERATION_ENABLED  # 16
    assert walk(sm, 0x02, 0x00) is S.SWITCH_ON_DISABLED  # 12
    assert walk(sm, 0x06, 0x02) is S.SWITCH_ON_DISABLED  # 7 by quick stop


def test_statusword_bits_match_what_base_node_402_reads() -> None:
    from canopen.profiles.p402 import State402

    sm = StateMachine()
    expected = [S.NOT_READY_TO_SWITCH_ON]
    seen = [sm.state_bits()]
    sm.power_up()
    for cw, state in ((0x00, S.SWITCH_ON_DISABLED), (0x06, S.READY_TO_SWITCH_ON), (0x07, S.SWITCHED_ON)):
        sm.write_controlword(cw)
        expected.append(state)
        seen.append(sm.state_bits())
    for cw, state in ((0x0F, S.OPERATION_ENABLED), (0x02, S.QUICK_STOP_ACTIVE)):
        sm.write_controlword(cw)
        expected.append(state)
        seen.append(sm.state_bits())
    sm.fault()
    expected.append(S.FAULT_REACTION_ACTIVE)
    seen.append(sm.state_bits())
    sm.tick()
    expected.append(S.FAULT)
    seen.append(sm.state_bits())
    for state, sw in zip(expected, seen, strict=True):
        matches = [name for name, (mask, bits) in State402.SW_MASK.items() if sw & mask == bits]
        assert matches[0] == state.value, (state, hex(sw), matches)


def test_fault_reaction_then_fault_then_reset_only_on_the_rising_edge() -> None:
    sm = StateMachine()
    sm.power_up()
    walk(sm, 0x06, 0x07, 0x0F)
    assert sm.fault()
    assert sm.state is S.FAULT_REACTION_ACTIVE
    assert not sm.fault()  # already faulted
    assert walk(sm, 0x00, 0x80) is S.FAULT_REACTION_ACTIVE  # no command leaves the reaction
    sm.tick()
    assert sm.state is S.FAULT
    assert walk(sm, 0x80) is S.FAULT  # bit 7 already high: no edge
    assert walk(sm, 0x0F, 0x06) is S.FAULT  # only a fault reset leaves FAULT
    assert walk(sm, 0x00) is S.FAULT
    assert sm.write_controlword(0x80)
    assert sm.state is S.SWITCH_ON_DISABLED  # 15


def make_drive(cfg: Config, emcys: list[tuple[int, int]]) -> Cia402Drive:
    d = Cia402Drive.from_config(cfg, emcy=lambda code, reg: emcys.append((code, reg)))
    d.power_up()
    return d


def enable(d: Cia402Drive) -> None:
    for cw in (0x06, 0x07, 0x0F):
        d.write_controlword(cw)


def test_cst_torque_becomes_clamped_current_at_sync_only(default_cfg: Config) -> None:
    d = make_drive(default_cfg, [])
    kt = default_cfg.rig.motor.torque_constant_nm_per_a
    limit = default_cfg.rig.drive.current_limit_a
    assert d.rated_torque_mnm == round(kt * limit * 1000)
    enable(d)
    d.write_target_torque(500)
    assert d.on_sync() == 0.0  # mode 0: no torque
    assert d.write_mode(obj.MODE_CST)
    assert d.current_a == 0.0  # the new target waits for the SYNC
    assert d.on_sync() == pytest.approx(0.5 * d.rated_torque_mnm / 1000 / kt)
    assert d.statusword & 0x1000 and not d.statusword & 0x0800
    d.write_target_torque(-3000)
    assert d.on_sync() == -limit
    assert d.statusword & 0x0800  # internal limit active
    d.write_controlword(0x07)
    assert d.current_a == 0.0  # leaving OPERATION ENABLED cuts the torque at once
    assert d.torque_actual(limit) == round(kt * limit * 1e6 / d.rated_torque_mnm)


def test_only_cst_and_no_mode_are_accepted(default_cfg: Config) -> None:
    d = make_drive(default_cfg, [])
    assert d.write_mode(obj.MODE_CST)
    for refused in (1, 3, 4, 6, 8, 9, -1):
        assert not d.write_mode(refused)
        assert d.mode == obj.MODE_CST
    assert d.write_mode(obj.MODE_NONE)


@pytest.mark.parametrize(
    ("option", "state"),
    [
        (0, S.OPERATION_ENABLED),
        (1, S.FAULT_REACTION_ACTIVE),
        (2, S.SWITCH_ON_DISABLED),
        (3, S.QUICK_STOP_ACTIVE),
    ],
)
def test_communication_loss_reacts_per_abort_connection_option(
    default_cfg: Config, option: int, state: State
) -> None:
    emcys: list[tuple[int, int]] = []
    d = make_drive(default_cfg, emcys)
    d.write_mode(obj.MODE_CST)
    enable(d)
    d.write_target_torque(400)
    d.on_sync()
    d.abort_option = option
    d.communication_lost(obj.EMCY_RPDO_TIMEOUT)
    assert d.state is state
    assert emcys == [(obj.EMCY_RPDO_TIMEOUT, obj.ERR_REG_GENERIC | obj.ERR_REG_COMMUNICATION)]
    assert d.error_code == obj.EMCY_RPDO_TIMEOUT
    assert d.current_a == 0.0  # whatever 0x6007 says: a lost master's setpoint is stale
    assert d.target_torque == (400 if option else 0)
    d.on_sync()  # no new RPDO: still no torque
    assert d.current_a == 0.0
    d.begin_cycle()
    assert d.state is (S.FAULT if option == 1 else state)
    # The fault reset edge (after disable voltage) clears the error with an EMCY "error reset".
    d.write_controlword(0x00)
    d.write_controlword(0x80)
    assert d.error_code == 0 and d.error_register == 0
    assert emcys[-1] == (0, 0)
    assert d.state is S.SWITCH_ON_DISABLED


def test_deadlines_arm_on_first_reception_and_report_once() -> None:
    sup = CommSupervisor()
    sup.configure("rpdo", {1: 0.005, 2: 0.0})
    sup.configure("heartbeat", {100: 0.02})
    assert sup.watched(("rpdo", 1)) and not sup.watched(("rpdo", 2))
    assert sup.expired(10.0) == []  # never seen: not armed
    sup.seen(("rpdo", 1), 0.001)
    sup.seen(("heartbeat", 100), 0.0)
    assert sup.expired(0.006) == []  # exactly the timeout is still in time
    assert sup.expired(0.007) == [("rpdo", 1)]
    assert sup.expired(0.008) == []  # reported once
    assert sup.expired(0.021) == [("heartbeat", 100)]
    sup.seen(("rpdo", 1), 0.1)
    sup.configure("rpdo", {1: 0.005})  # same timeout: stays armed
    assert sup.expired(0.2) == [("rpdo", 1)]


def test_pdo_mapping_checks_follow_cia301(default_cfg: Config) -> None:
    node = canopen.LocalNode(5, str(obj.eds_path()))
    tpdo = PdoTable(node, receive=False)
    rpdo = PdoTable(node, receive=True)
    assert [c.cob_id for c in tpdo.channels] == [0x185, 0x285, 0x385, 0x485]
    assert [c.valid for c in tpdo.channels] == [True, True, False, False]
    assert rpdo.channels[0].entries[0].index == obj.CONTROLWORD

    def refused(table: PdoTable, index: int, sub: int, value: int) -> int:
        with pytest.raises(SdoAbortedError) as e:
            table.check_write(index, sub, value)
        return e.value.code

    assert refused(tpdo, 0x1A00, 0, 0) == obj.ABORT_UNSUPPORTED_ACCESS  # TPDO1 is valid
    assert refused(tpdo, 0x1800, 1, 0x186) == obj.ABORT_VALUE_RANGE  # new COB-ID while valid
    assert refused(tpdo, 0x1800, 2, 0) == obj.ABORT_VALUE_RANGE  # acyclic: not offered
    assert refused(rpdo, 0x1601, 1, 0x60600008) == obj.ABORT_UNSUPPORTED_ACCESS  # sub 0 != 0
    tpdo.check_write(0x1A02, 1, 0x60410010)
    assert refused(tpdo, 0x1A02, 1, 0x60760020) == obj.ABORT_NOT_MAPPABLE  # 0x6076 not mappable
    assert refused(tpdo, 0x1A02, 1, 0x60410020) == obj.ABORT_GENERAL_PARAMETER  # wrong length
    assert refused(rpdo, 0x1602, 1, 0x60410010) == obj.ABORT_NOT_MAPPABLE  # statusword is ro
    node.data_store[0x1A02] = {s: (0x60640020).to_bytes(4, "little") for s in range(1, 4)}
    node.data_store[0x1A02][0] = b"\x00"
    tpdo.reload()
    assert refused(tpdo, 0x1A02, 0, 3) == obj.ABORT_MAP_LENGTH  # 96 bits
    tpdo.check_write(0x1A02, 0, 2)


def test_the_cia402_package_never_imports_the_control_law() -> None:
    for path in (ROOT / "firmware_model" / "cia402").glob("*.py"):
        tree = ast.parse(path.read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        # The config schema and the wire layer (units shared with the master) are shared; no law.
        bad = {
            n
            for n in names
            if n.startswith("dad_hil") and n != "dad_hil.config" and not n.startswith("dad_hil.wire")
        }
        assert not bad, f"{path} imports {bad}"


def test_eds_parses_with_import_od() -> None:
    od = canopen.import_od(str(obj.eds_path()), 1)
    assert od[0x1000].default == 0x00020192
    assert od[0x6502].default & obj.SUPPORTED_DRIVE_MODES
    for index, dtype in ((0x6071, 0x3), (0x6077, 0x3), (0x6064, 0x4), (0x6041, 0x6), (0x6007, 0x3)):
        assert od[index].data_type == dtype, hex(index)
    assert od[0x60E4][1].data_type == 0x4 and od[0x60E4][1].pdo_mappable
    assert od[0x1400][1].default == 0x201 and od[0x1800][1].default == 0x181
    assert len(od[0x1A00]) == 9 and len(od[0x1600]) == 9  # sub 0 + 8 entries
    for index in (0x1001, 0x1016, 0x1017, 0x1018, 0x603F, 0x6040, 0x6060, 0x6061, 0x6076):
        assert index in od, hex(index)

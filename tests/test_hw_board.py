"""The board's netlist, the pin map and the firmware agree: every element wired from its pin-map line
through a gate resistor to a BF1101WR across its feed, no MCU pin on two nets, UART pins free."""

from __future__ import annotations

import csv
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from polo.hw import codegen
from polo.link import constants as c
from polo.sdr.emulator.board import FirmwareCore, lines_to_open

BOARD = Path(codegen.HW_DIR) / "board"
_NODE_TEXT = r'\(node \(ref "[^"]+"\) \(pin "\d+"\)(?: \(pinfunction "[^"]+"\))?\)'
_NET = re.compile(r'\(net \(code "\d+"\) \(name "([^"]+)"\)((?: ' + _NODE_TEXT + r')+)\)')
_NODE = re.compile(r'\(node \(ref "([^"]+)"\) \(pin "(\d+)"\)')
_COMP = re.compile(r'\(comp \(ref "([^"]+)"\) \(value "([^"]+)"\)')


def _netlist() -> tuple[dict[str, set[tuple[str, int]]], dict[str, str]]:
    text = (BOARD / "polo-control.net").read_text()
    nets = {m.group(1): {(r, int(p)) for r, p in _NODE.findall(m.group(2))} for m in _NET.finditer(text)}
    parts = dict(_COMP.findall(text))
    return nets, parts


def test_netlist_parses_completely():
    text = (BOARD / "polo-control.net").read_text()
    nets, parts = _netlist()
    assert len(nets) == text.count("(net (code") and len(parts) == text.count("(comp (ref")
    assert '(pin "8") (pinfunction "P2.0")' in text


def test_every_element_is_wired_from_its_pin_map_line_to_a_switch_across_its_feed():
    nets, parts = _netlist()
    d = codegen.load()
    for i, pin in enumerate(d.elements, start=1):
        switch = nets[f"SW{i}"]
        assert ("U1", codegen.DIP20_PIN[pin.name]) in switch
        resistor = next(ref for ref, _ in switch if ref.startswith("R"))
        gate = next(nodes for nodes in nets.values() if (resistor, 2) in nodes)
        assert {(f"Q{i}", codegen.BF1101_G1), (f"Q{i}", codegen.BF1101_G2)} <= gate
        assert nets[f"FEED{i}"] == {(f"Q{i}", codegen.BF1101_D), (f"AE{i}", 1)}
        assert {(f"Q{i}", codegen.BF1101_S), (f"AE{i}", 2)} <= nets["GND"]
        assert parts[f"Q{i}"] == "BF1101WR"


def test_no_pin_on_two_nets_and_uart_pins_only_to_the_launchpad():
    nets, parts = _netlist()
    owners: dict[tuple[str, int], list[str]] = defaultdict(list)
    for name, nodes in nets.items():
        for node in nodes:
            owners[node].append(name)
    assert all(len(v) == 1 for v in owners.values()), {k: v for k, v in owners.items() if len(v) > 1}
    d = codegen.load()
    for net, pin in (("UART_RXD", d.uart_rxd), ("UART_TXD", d.uart_txd)):
        assert nets[net] == {("U1", codegen.DIP20_PIN[pin.name]), ("J1", 1 if net == "UART_RXD" else 2)}
    element_pins = {codegen.DIP20_PIN[p.name] for p in d.elements}
    assert not element_pins & {codegen.DIP20_PIN[d.uart_rxd.name], codegen.DIP20_PIN[d.uart_txd.name]}
    assert parts["U1"] == d.pinmap["mcu"]


def test_bom_counts_match_the_netlist():
    _, parts = _netlist()
    rows = list(csv.DictReader((BOARD / "bom.csv").open()))
    assert sum(int(r["quantity"]) for r in rows) == len(parts)
    switches = next(r for r in rows if r["value"] == "BF1101WR")
    assert int(switches["quantity"]) == c.MAX_ELEMENTS


def test_compiled_firmware_pin_tables_match_the_pin_map():
    """Hold each state on the host build of the core and read the lines back through the pin map."""
    from polo.link.frame import decode_reply, encode_request

    core = FirmwareCore()
    for state in range(0, c.MAX_ELEMENTS + 1):
        reply = decode_reply(core.feed(encode_request(state, c.Command.HOLD, bytes([state])))[:-1])
        assert reply.status == c.ErrorCode.OK
        p1, p2 = core.lines()
        opened = lines_to_open(np.array([p1]), np.array([p2]))[0]
        np.testing.assert_array_equal(opened, np.arange(1, c.MAX_ELEMENTS + 1) == state)

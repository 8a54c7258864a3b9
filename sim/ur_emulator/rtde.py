"""RTDE wire protocol (port 30004) of the emulated UR controller: framing, types, recipes.

Packets are big-endian ``uint16 size`` (including the 3-byte header), ``uint8 type``, then the
payload (UR-RTDE.md). :class:`PacketReader` reassembles packets from partial socket reads;
:func:`encode_packet` frames one. :data:`VARIABLES` maps every RTDE field name the emulator
knows to its RTDE type; :class:`Recipe` encodes and decodes data packages in recipe order.
Values the twin does not model are sent as zeros of their type.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import cast

from control.errors import CoilPilotError

HEADER = struct.Struct(">HB")
"""Packet header: size (bytes, header included), type."""


class PacketType:
    """RTDE packet type codes (ASCII letters)."""

    REQUEST_PROTOCOL_VERSION = 86  # 'V'
    GET_URCONTROL_VERSION = 118  # 'v'
    TEXT_MESSAGE = 77  # 'M'
    DATA_PACKAGE = 85  # 'U'
    SETUP_OUTPUTS = 79  # 'O'
    SETUP_INPUTS = 73  # 'I'
    START = 83  # 'S'
    PAUSE = 80  # 'P'


class ProtocolError(CoilPilotError):
    """A client sent a packet the RTDE protocol does not allow (the message says which)."""


TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
"""struct codes (big-endian) of the RTDE types."""

_VECTOR_LENGTH = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}


def _variables() -> dict[str, str]:
    v6 = (
        "target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
        "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
        "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage "
        "payload_inertia ft_raw_wrench actual_current_window actual_current_as_torque "
        "target_current_as_torque"
    )
    doubles = (
        "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
        "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
        "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
        "euromap67_24V_voltage euromap67_24V_current tool_analog_input0 tool_analog_input1 "
        "tool_output_current tool_temperature tcp_force_scalar payload "
        "joint_position_deviation_ratio collision_detection_ratio "
        "actual_robot_energy_consumed actual_robot_braking_energy_dissipated "
        "target_speed_fraction_limit"
    )
    uint32 = (
        "runtime_state robot_status_bits safety_status_bits analog_io_types "
        "euromap67_input_bits euromap67_output_bits tool_mode tool_analog_input_types "
        "output_bit_registers0_to_31 output_bit_registers32_to_63 script_control_line "
        "input_bit_registers0_to_31 input_bit_registers32_to_63 speed_slider_mask"
    )
    table: dict[str, str] = {}
    for names, kind in (
        (v6, "VECTOR6D"),
        (doubles, "DOUBLE"),
        (uint32, "UINT32"),
        ("robot_mode safety_mode safety_status tool_output_voltage", "INT32"),
        ("actual_digital_input_bits actual_digital_output_bits", "UINT64"),
        ("actual_tool_accelerometer elbow_position elbow_velocity payload_cog", "VECTOR3D"),
        ("joint_mode", "VECTOR6INT32"),
        ("tool_output_mode tool_digital_output0_mode tool_digital_output1_mode", "UINT8"),
        (
            "standard_digital_output_mask standard_digital_output "
            "configurable_digital_output_mask configurable_digital_output "
            "tool_digital_output_mask tool_digital_output standard_analog_output_mask "
            "standard_analog_output_type",
            "UINT8",
        ),
        ("standard_analog_output_0 standard_analog_output_1 speed_slider_fraction", "DOUBLE"),
        ("external_force_torque", "VECTOR6D"),
    ):
        for name in names.split():
            table[name] = kind
    for direction in ("input", "output"):
        for i in range(48):
            table[f"{direction}_int_register_{i}"] = "INT32"
            table[f"{direction}_double_register_{i}"] = "DOUBLE"
        for i in range(64, 128):
            table[f"{direction}_bit_register_{i}"] = "BOOL"
    return table


VARIABLES: Mapping[str, str] = _variables()
"""RTDE field name -> RTDE type, for every field the emulator can stream or accept."""

INPUTS = frozenset(
    {
        "standard_digital_output_mask",
        "standard_digital_output",
        "configurable_digital_output_mask",
        "configurable_digital_output",
        "tool_digital_output_mask",
        "tool_digital_output",
        "standard_analog_output_mask",
        "standard_analog_output_type",
        "standard_analog_output_0",
        "standard_analog_output_1",
        "speed_slider_mask",
        "speed_slider_fraction",
        "external_force_torque",
        "input_bit_registers0_to_31",
        "input_bit_registers32_to_63",
    }
)
"""Fields other than the ``input_*_register_N`` a client may write (setup inputs)."""


def is_input(name: str) -> bool:
    """Whether ``name`` is a field a client may write (an RTDE input)."""
    return name in INPUTS or name.startswith(("input_int_", "input_double_", "input_bit_register_"))


def parse_names(payload: bytes) -> tuple[str, ...]:
    """The comma-separated field names of a setup request (empty names, as from a trailing
    comma, dropped)."""
    return tuple(n for n in payload.decode("ascii").split(",") if n)


def zero(kind: str) -> object:
    """The zero value of an RTDE type."""
    if kind in _VECTOR_LENGTH:
        return (0.0 if kind.endswith("D") else 0,) * _VECTOR_LENGTH[kind]
    return False if kind == "BOOL" else 0.0 if kind == "DOUBLE" else 0


@dataclass(frozen=True)
class Recipe:
    """One output or input recipe: its id, field names and their RTDE types."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    @functools.cached_property
    def packer(self) -> struct.Struct:
        """The struct of a data package's values (recipe id excluded)."""
        return struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in self.types))

    def encode(self, values: Mapping[str, object]) -> bytes:
        """A data package ('U') with this recipe's values taken from ``values`` (zeros for
        fields missing there), framed."""
        flat: list[object] = []
        for name, kind in zip(self.names, self.types, strict=True):
            value = values.get(name)
            if value is None:
                value = zero(kind)
            if kind in _VECTOR_LENGTH:
                flat.extend(cast(Sequence[object], value))
            else:
                flat.append(value)
        payload = bytes([self.recipe_id]) + self.packer.pack(*flat)
        return encode_packet(PacketType.DATA_PACKAGE, payload)

    def decode(self, payload: bytes) -> dict[str, object]:
        """Field values of a data package's payload after the recipe id byte.

        Raises:
            ProtocolError: the payload's length does not match the recipe.
        """
        packer = self.packer
        if len(payload) != packer.size:
            raise ProtocolError(
                f"data package for recipe {self.recipe_id} has {len(payload)} bytes, the "
                f"recipe needs {packer.size}"
            )
        flat = packer.unpack(payload)
        values: dict[str, object] = {}
        k = 0
        for name, kind in zip(self.names, self.types, strict=True):
            n = _VECTOR_LENGTH.get(kind, 1)
            values[name] = flat[k] if n == 1 else tuple(flat[k : k + n])
            k += n
        return values


def encode_packet(packet_type: int, payload: bytes = b"") -> bytes:
    """Frame ``payload`` as an RTDE packet of ``packet_type``."""
    return HEADER.pack(HEADER.size + len(payload), packet_type) + payload


def setup_reply(recipe_id: int, types: Sequence[str]) -> bytes:
    """The payload of a setup-outputs/-inputs reply: recipe id, comma-separated types."""
    return bytes([recipe_id]) + ",".join(types).encode("ascii")


class PacketReader:
    """Reassembles RTDE packets from a byte stream that arrives in arbitrary pieces."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        """Add received bytes; return the complete packets ``(type, payload)`` now available.

        Raises:
            ProtocolError: a header announces a size below the header's own.
        """
        self._buffer.extend(data)
        packets: list[tuple[int, bytes]] = []
        while len(self._buffer) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buffer)
            if size < HEADER.size:
                raise ProtocolError(f"RTDE packet size {size} is below the 3-byte header")
            if len(self._buffer) < size:
                break
            packets.append((kind, bytes(self._buffer[HEADER.size : size])))
            del self._buffer[:size]
        return packets

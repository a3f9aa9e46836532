"""
CDR fast path of the replay and the nodes: JointState and Float64MultiArray read and written.

ROS 2 stores a message as CDR (XCDR1): a 4-byte encapsulation header (``00 01 00 00`` for
little endian), then the fields in order, each primitive aligned to its size counted from the
end of the header, a string as a uint32 length (bytes + 1) then its UTF-8 bytes and a NUL, a
sequence as a uint32 count then its elements (a float64 sequence aligned to 8 only when it is
not empty, as rosbags writes it), padding bytes zero. The layouts read and written here:

    std_msgs/Header             int32 sec, uint32 nanosec, string frame_id
    sensor_msgs/JointState      Header, string[] name, float64[] position, velocity, effort
    std_msgs/Float64MultiArray  MultiArrayLayout (MultiArrayDimension[] dim: string label,
                                uint32 size, uint32 stride; uint32 data_offset), float64[] data

:func:`encode_joint_state` and :func:`encode_float64_multi_array` give the bytes rosbags'
``serialize_cdr`` gives (tested byte for byte), which are also the bytes FastDDS puts on the
wire for the same message (padding zeroed). The decoders return None for anything they do not
read themselves (big-endian data, a malformed or truncated message, text that is not UTF-8,
more than 3 bytes after the last field): the caller then decodes with rosbags (or rclpy), which
also raises the error a bad message deserves. No ROS, no rosbags import.
"""

from functools import lru_cache
import struct
from typing import List, NamedTuple, Optional, Sequence, Tuple

import numpy as np


#: the encapsulation header of little-endian plain CDR
CDR_LE = b'\x00\x01\x00\x00'


#: bytes after the last field that a message may carry (padding to 4), as rosbags allows
MAX_TRAILING = 3
_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')
_F64 = np.dtype('<f8')


class JointStateData(NamedTuple):
    """A decoded ``sensor_msgs/msg/JointState``: stamp, frame, names and three arrays."""

    sec: int                # s, header.stamp.sec
    nanosec: int            # ns, header.stamp.nanosec
    frame_id: str
    name: List[str]
    position: np.ndarray    # rad (float64, read-only view of the message's bytes)
    velocity: np.ndarray    # rad/s
    effort: np.ndarray      # N m

    @property
    def stamp_ns(self) -> int:
        """Return header.stamp as integer nanoseconds."""
        return self.sec * 1_000_000_000 + self.nanosec


def _string(raw: bytes, pos: int) -> Tuple[str, int]:
    # pos is 4-aligned (relative to the header's end) by the caller
    (length,) = _U32.unpack_from(raw, pos)
    pos += 4
    end = pos + length
    if length == 0 or end > len(raw) or raw[end - 1] != 0:
        raise ValueError('bad string')
    return raw[pos:end - 1].decode(), end


def _align(pos: int, size: int) -> int:
    # pos counts from the start of ``raw``: the alignment counts from the header's end (4)
    return 4 + ((pos - 4 + size - 1) & -size)


def _f64_sequence(raw: bytes, pos: int) -> Tuple[np.ndarray, int]:
    pos = _align(pos, 4)
    (count,) = _U32.unpack_from(raw, pos)
    pos += 4
    if count:
        pos = _align(pos, 8)
    end = pos + 8 * count
    if end > len(raw):
        raise ValueError('sequence past the end')
    return np.frombuffer(raw, dtype=_F64, count=count, offset=pos), end


def decode_joint_state(raw: bytes) -> Optional[JointStateData]:
    """
    Read a little-endian JointState's CDR; None when it is anything else (see the module).

    A stream repeats its frame and joint names: when the bytes from the frame to the last name
    are those of the previous message, they are not parsed again.

    :param raw: the serialized message, encapsulation header included
    """
    if raw[:4] != CDR_LE:
        return None
    try:
        sec, nanosec = _STAMP.unpack_from(raw, 4)
        last = _last_names_block
        if last is not None and raw.startswith(last[0], 12):
            block, frame_id, names = last
            pos = 12 + len(block)
        else:
            frame_id, pos = _string(raw, 12)
            pos = _align(pos, 4)
            (count,) = _U32.unpack_from(raw, pos)
            pos += 4
            if 5 * count > len(raw) - pos:  # a string takes at least 5 bytes
                return None
            names = []
            for _ in range(count):
                name, pos = _string(raw, _align(pos, 4))
                names.append(name)
            _remember_names_block(raw[12:pos], frame_id, names)
        position, pos = _f64_sequence(raw, pos)
        velocity, pos = _f64_sequence(raw, pos)
        effort, pos = _f64_sequence(raw, pos)
    except (ValueError, struct.error):  # UnicodeDecodeError is a ValueError
        return None
    if len(raw) - pos > MAX_TRAILING:
        return None
    return JointStateData(sec, nanosec, frame_id, list(names), position, velocity, effort)


#: (bytes from the frame_id to the last name, frame_id, names) of the last JointState read
_last_names_block: Optional[Tuple[bytes, str, Tuple[str, ...]]] = None


def _remember_names_block(block: bytes, frame_id: str, names: Sequence[str]) -> None:
    global _last_names_block
    _last_names_block = (block, frame_id, tuple(names))


def decode_float64_multi_array(raw: bytes) -> Optional[np.ndarray]:
    """
    Return the ``data`` of a little-endian Float64MultiArray's CDR; None when anything else.

    :param raw: the serialized message, encapsulation header included
    :returns: float64 values (a read-only view of ``raw``)
    """
    if raw[:4] != CDR_LE:
        return None
    try:
        (dims,) = _U32.unpack_from(raw, 4)
        pos = 8
        if 13 * dims > len(raw) - pos:  # a dimension takes at least 13 bytes
            return None
        for _ in range(dims):
            _, pos = _string(raw, _align(pos, 4))
            pos = _align(pos, 4) + 8          # uint32 size, uint32 stride
        pos = _align(pos, 4) + 4              # uint32 data_offset
        data, pos = _f64_sequence(raw, pos)
    except (ValueError, struct.error):
        return None
    if len(raw) - pos > MAX_TRAILING:
        return None
    return data


def _put_string(out: bytearray, text: str) -> None:
    data = text.encode()
    out += _U32.pack(len(data) + 1)
    out += data
    out.append(0)


def _pad(out: bytearray, size: int) -> None:
    out += bytes(-(len(out) - 4) % size)


@lru_cache(maxsize=64)
def _names_block(frame_id: str, names: Tuple[str, ...]) -> bytes:
    """Return the bytes from the frame_id to the last name (they start at offset 12)."""
    out = bytearray(12)  # header and stamp: only the length counts here
    _put_string(out, frame_id)
    _pad(out, 4)
    out += _U32.pack(len(names))
    for name in names:
        _pad(out, 4)
        _put_string(out, name)
    return bytes(out[12:])


def encode_joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] = (),
                       velocity: Sequence[float] = (), effort: Sequence[float] = (),
                       frame_id: str = '') -> bytes:
    """
    Return a JointState's little-endian CDR, the bytes rosbags' ``serialize_cdr`` gives.

    The arguments are those of :func:`manip_observer.bag.bagfile.joint_state`.

    :param t_ns: header stamp (ns, >= 0)
    :param names: joint names
    :param position: rad
    :param velocity: rad/s
    :param effort: N m
    :param frame_id: the header's frame
    """
    out = bytearray(CDR_LE)
    out += _STAMP.pack(*divmod(int(t_ns), 1_000_000_000))
    out += _names_block(frame_id, tuple(names))
    for values in (position, velocity, effort):
        values = np.asarray(values, dtype=_F64).ravel()
        _pad(out, 4)
        out += _U32.pack(values.size)
        if values.size:
            _pad(out, 8)
            out += values.tobytes()
    return bytes(out)


def encode_float64_multi_array(data: Sequence[float]) -> bytes:
    """
    Return a Float64MultiArray's little-endian CDR with an empty layout (what the nodes send).

    :param data: the values
    """
    values = np.asarray(data, dtype=_F64).ravel()
    out = bytearray(CDR_LE)
    out += _U32.pack(0)            # layout.dim: none
    out += _U32.pack(0)            # layout.data_offset
    out += _U32.pack(values.size)
    if values.size:
        _pad(out, 8)
        out += values.tobytes()
    return bytes(out)


__all__ = ['CDR_LE', 'JointStateData', 'decode_float64_multi_array', 'decode_joint_state',
           'encode_float64_multi_array', 'encode_joint_state']

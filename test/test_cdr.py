"""The replay's CDR fast path against rosbags' serializer and deserializer, byte for byte."""

from manip_observer.bag.bagfile import float64_multi_array, joint_state, serialize, typestore
from manip_observer.bag.cdr import (decode_float64_multi_array, decode_joint_state,
                                    encode_float64_multi_array, encode_joint_state)
import numpy as np
import pytest

JS = 'sensor_msgs/msg/JointState'
F64 = 'std_msgs/msg/Float64MultiArray'

#: names and frames that move every alignment: empty, 1-7 bytes, long, multi-byte UTF-8
NAMES = [[], ['a'], ['shoulder', 'elbow'], ['ab', 'abc', 'abcd', 'abcde'],
         ['j' * 300, 'x'], ['épaule', 'coude', '肘'], ['', 'q']]
FRAMES = ['', 'b', 'base_link', 'ø' * 5]


def _cases():
    rng = np.random.default_rng(5)
    for names in NAMES:
        for frame in FRAMES:
            n = len(names)
            for sizes in ((n, n, 0), (n, 0, 0), (0, 0, 0), (n, n, n), (3, 1, 2)):
                arrays = [rng.normal(size=k) * 10.0 ** rng.integers(-3, 4) for k in sizes]
                stamp = int(rng.integers(0, 2**31)) * 1_000_000_000 + int(rng.integers(0, 10**9))
                yield stamp, names, frame, arrays


def test_encode_joint_state_is_byte_identical_to_rosbags():
    count = 0
    for stamp, names, frame, (pos, vel, eff) in _cases():
        want = serialize(joint_state(stamp, names, pos, vel, eff, frame_id=frame), JS)
        got = encode_joint_state(stamp, names, pos, vel, eff, frame_id=frame)
        assert got == want, (names, frame, [len(x) for x in (pos, vel, eff)])
        count += 1
    assert count == len(NAMES) * len(FRAMES) * 5


def test_encode_takes_lists_and_special_values():
    values = [0.0, -0.0, float('inf'), float('nan'), 1e-310]
    want = serialize(joint_state(5, ['a'] * 5, values, [1, 2, 3, 4, 5]), JS)
    assert encode_joint_state(5, ['a'] * 5, values, [1, 2, 3, 4, 5]) == want


def test_decode_joint_state_matches_rosbags():
    store = typestore()
    for stamp, names, frame, arrays in _cases():
        raw = serialize(joint_state(stamp, names, *arrays, frame_id=frame), JS)
        ref = store.deserialize_cdr(raw, JS)
        got = decode_joint_state(raw)
        assert got is not None
        assert got.stamp_ns == stamp
        assert (got.sec, got.nanosec) == (ref.header.stamp.sec, ref.header.stamp.nanosec)
        assert got.frame_id == ref.header.frame_id == frame
        assert got.name == list(ref.name) == list(names)
        for mine, theirs in zip((got.position, got.velocity, got.effort),
                                (ref.position, ref.velocity, ref.effort)):
            assert mine.dtype == np.float64
            assert mine.tobytes() == np.asarray(theirs).tobytes()
        # and back: decode then encode is the identity on the bytes
        assert encode_joint_state(got.stamp_ns, got.name, got.position, got.velocity,
                                  got.effort, frame_id=got.frame_id) == raw


def test_decode_float64_multi_array_matches_rosbags():
    store = typestore()
    rng = np.random.default_rng(9)
    types = store.types
    for n in (0, 1, 2, 7):
        data = rng.normal(size=n)
        raw = serialize(float64_multi_array(data), F64)
        assert decode_float64_multi_array(raw).tobytes() == data.tobytes()
        # a layout with dimensions (labels of several lengths) and a data offset
        dims = [types['std_msgs/msg/MultiArrayDimension'](label=label, size=n, stride=n)
                for label in ('', 'joints', 'xyz')[:1 + n % 3]]
        layout = types['std_msgs/msg/MultiArrayLayout'](dim=dims, data_offset=3)
        msg = types[F64](layout=layout, data=data)
        raw = serialize(msg, F64)
        ref = store.deserialize_cdr(raw, F64)
        assert decode_float64_multi_array(raw).tobytes() == np.asarray(ref.data).tobytes()


def test_encode_float64_multi_array_is_byte_identical_to_rosbags():
    rng = np.random.default_rng(11)
    for n in (0, 1, 2, 3, 7, 64):
        data = rng.normal(size=n) * 10.0 ** rng.integers(-3, 4)
        raw = encode_float64_multi_array(data)
        assert raw == serialize(float64_multi_array(data), F64)
        assert decode_float64_multi_array(raw).tobytes() == data.tobytes()
    assert encode_float64_multi_array([1, 2]) == encode_float64_multi_array([1.0, 2.0])


@pytest.mark.parametrize('cut', [1, 3, 5, 9, 20])
def test_truncated_or_foreign_data_is_left_to_rosbags(cut):
    raw = serialize(joint_state(7, ['shoulder', 'elbow'], [1.0, 2.0], [3.0, 4.0]), JS)
    assert decode_joint_state(raw[:-cut]) is None
    effort = serialize(float64_multi_array([1.0, 2.0]), F64)
    assert decode_float64_multi_array(effort[:max(0, len(effort) - cut)]) is None


def test_big_endian_bad_text_and_trailing_bytes_are_left_to_rosbags():
    store = typestore()
    msg = joint_state(7, ['shoulder'], [1.0])
    big = bytes(store.serialize_cdr(msg, JS, little_endian=False))
    assert big[:2] == b'\x00\x00'
    assert decode_joint_state(big) is None
    raw = serialize(msg, JS)
    assert decode_joint_state(raw + b'\x00' * 3) is not None   # padding rosbags accepts
    assert decode_joint_state(raw + b'\x00' * 4) is None       # rosbags: size mismatch
    bad = raw.replace(b'shoulder', b'\xffhoulder')
    assert decode_joint_state(bad) is None
    no_nul = bytearray(raw)
    no_nul[raw.index(b'shoulder') + 8] = 1
    assert decode_joint_state(bytes(no_nul)) is None
    huge = bytearray(raw)
    # offsets: 4 header, 8 stamp, 4 + 1 + 3 the empty frame_id and its padding, the count
    assert huge[20:24] == (1).to_bytes(4, 'little')
    huge[20:24] = (10**6).to_bytes(4, 'little')                # name count past the end
    assert decode_joint_state(bytes(huge)) is None


def test_replay_output_is_the_same_bytes_without_the_fast_path(tmp_path, monkeypatch):
    # the whole output bag of a sample replay, with the fast path and with rosbags only
    from pathlib import Path

    from manip_observer.cli.replay_bag import build_parser
    from manip_observer.offline import replay as replay_bag
    from rosbags.rosbag2 import Reader

    bag = Path(__file__).resolve().parent.parent / 'bags' / 'puma_paper_sqlite3'

    def replay(out):
        args = build_parser().parse_args([str(bag), '-o', str(out)])
        # INPUT_BAG... parses to a list: one bag here
        summary = replay_bag.replay(replay_bag.ReplaySettings.from_options(args,
                                                                           input=args.input[0]))
        with Reader(out) as reader:
            return summary, [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]

    fast_summary, fast = replay(tmp_path / 'fast')
    monkeypatch.setattr(replay_bag, 'decode_joint_state', lambda raw: None)
    monkeypatch.setattr(replay_bag, 'decode_float64_multi_array', lambda raw: None)
    monkeypatch.setattr(replay_bag, 'encode_joint_state',
                        lambda *a, frame_id='': serialize(joint_state(*a, frame_id=frame_id), JS))
    slow_summary, slow = replay(tmp_path / 'slow')
    assert fast_summary['estimated'] > 1000
    assert sum(topic == '/joint_states_estimated' for topic, *_ in fast) == \
        fast_summary['estimated']
    assert fast == slow
    for key in ('read', 'estimated', 'rejected', 'est_err_rms'):
        assert fast_summary[key] == slow_summary[key]

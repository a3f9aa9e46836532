"""Crash-safe recording and reindexing, without ROS: kills, torn tails, split bags, stale data."""

from pathlib import Path
import subprocess
import sys

from manip_observer.bag.bagfile import (BagError, BagReader, joint_state, serialize, STORAGES,
                                        typestore)
from manip_observer.bag.recording import RecordingBag
from manip_observer.bag.reindex import reindex
from manip_observer.cli.reindex_bag import main as reindex_main
import pytest
from rosbags.highlevel import AnyReader
import yaml

T0 = 1_700_000_000_000_000_000  # ns
PERIOD = 6_666_667  # ns, 150 Hz
JS = 'sensor_msgs/msg/JointState'
BIN = Path(sys.executable).parent

# A recorder that writes n messages, commits after the first `committed`, then dies (os._exit:
# no close, no flush of what is pending), as under SIGKILL.
KILLED = """
import os, sys
from manip_observer.bag.bagfile import joint_state, serialize
from manip_observer.bag.recording import RecordingBag
n, committed = int(sys.argv[3]), int(sys.argv[4])
bag = RecordingBag(sys.argv[1], sys.argv[2], commit_period=1e9).open()
js = bag.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
for i in range(n):
    t = {t0} + i * {period}
    bag.write(js, t, serialize(joint_state(t, ['a'], [float(i)]), 'sensor_msgs/msg/JointState'))
    if i + 1 == committed:
        bag.commit()
os._exit(0)
""".format(t0=T0, period=PERIOD)


def killed_bag(path: Path, storage: str, n: int = 300, committed: int = 200) -> Path:
    """Return a bag whose recorder died after committing ``committed`` of ``n`` messages."""
    subprocess.run([sys.executable, '-c', KILLED, str(path), storage, str(n), str(committed)],
                   check=True, timeout=60)
    return path


def positions(path: Path) -> list:
    """Return the recorded sequence numbers, in log-time order."""
    with BagReader(path) as reader:
        return [int(reader.deserialize(m.rawdata, m.msgtype).position[0])
                for m in reader.messages()]


def write(bag: RecordingBag, topic_id: int, i: int, t: int) -> None:
    """Write joint state number ``i`` at log time ``t``."""
    bag.write(topic_id, t, serialize(joint_state(t, ['a'], [float(i)]), JS))


@pytest.mark.parametrize('storage', STORAGES)
def test_closed_bag_reads_in_place_with_rosbags(tmp_path, storage):
    path = tmp_path / 'bag'
    bag = RecordingBag(path, storage, custom_data={'recorder': 'test'}).open()
    assert path.is_dir() and not (path / 'metadata.yaml').exists()  # in place, incomplete
    js = bag.add_topic('/joint_states', JS)
    for i in range(100):
        write(bag, js, i, T0 + i * PERIOD)
    bag.close()
    bag.close()  # idempotent
    assert sorted(p.name for p in path.iterdir()) == sorted(
        ['metadata.yaml', 'bag_0' + ('.db3' if storage == 'sqlite3' else '.mcap')])
    assert positions(path) == list(range(100))
    with AnyReader([path], default_typestore=typestore()) as reader:
        assert reader.message_count == 100
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['custom_data'] == {'recorder': 'test'}
    assert meta['files'][0]['message_count'] == 100


@pytest.mark.parametrize('storage', STORAGES)
def test_killed_recorder_keeps_what_was_committed(tmp_path, storage):
    path = killed_bag(tmp_path / 'bag', storage)
    assert not (path / 'metadata.yaml').exists()
    with pytest.raises(BagError, match='incomplete bag.*reindex_bag'):
        BagReader(path).open()
    summary = reindex(path)
    assert summary['message_count'] == 200 and not summary['had_metadata']
    assert positions(path) == list(range(200))
    assert not [p for p in path.iterdir() if p.name.endswith(('-wal', '-shm'))]
    with AnyReader([path], default_typestore=typestore()) as reader:  # at BAG's own path
        assert reader.message_count == 200
    custom = yaml.safe_load((path / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']['custom_data']
    assert custom['recovered'] == 'true' and custom['recovered_by'] == 'reindex_bag'
    assert custom['recovered_from'] == 'missing metadata.yaml'


@pytest.mark.parametrize('cut', [1, 9, 100, 3000])
def test_torn_mcap_tail_is_cut_after_the_last_whole_chunk(tmp_path, cut):
    path = tmp_path / 'bag'
    bag = RecordingBag(path, 'mcap', commit_period=1e9).open()
    js = bag.add_topic('/joint_states', JS)
    for i in range(300):
        write(bag, js, i, T0 + i * PERIOD)
        if (i + 1) % 100 == 0:
            bag.commit()  # three chunks of 100, each followed by its message index
    bag._file.f.close()  # dies here: no summary, no footer
    (storage,) = path.glob('*.mcap')
    data = storage.read_bytes()
    storage.write_bytes(data[:len(data) - cut])  # a torn write at the end
    reindex(path)
    seq = positions(path)
    # the cut fell in the last chunk's index (kept: the index is rebuilt) or in the chunk
    assert seq in (list(range(300)), list(range(200)))
    assert len(seq) == (300 if cut < 100 * 16 + 15 else 200)
    with AnyReader([path], default_typestore=typestore()) as reader:
        assert reader.message_count == len(seq)


@pytest.mark.parametrize('storage', STORAGES)
def test_stale_metadata_is_rebuilt(tmp_path, storage):
    path = tmp_path / 'bag'
    bag = RecordingBag(path, storage).open()
    js = bag.add_topic('/joint_states', JS)
    for i in range(50):
        write(bag, js, i, T0 + i * PERIOD)
    bag.close()
    meta_path = path / 'metadata.yaml'
    meta = yaml.safe_load(meta_path.read_text())
    meta['rosbag2_bagfile_information']['message_count'] = 7
    meta_path.write_text(yaml.safe_dump(meta))
    summary = reindex(path)
    assert summary['had_metadata'] and summary['message_count'] == 50
    with BagReader(path) as reader:
        assert reader.message_count == 50
    assert positions(path) == list(range(50))


@pytest.mark.parametrize('storage', STORAGES)
def test_split_files_are_merged_by_log_time(tmp_path, storage):
    # by size: a new file after each commit; the two files' log times interleave
    path = tmp_path / 'bag'
    bag = RecordingBag(path, storage, split_size_mb=1e-6, commit_period=1e9).open()
    js = bag.add_topic('/joint_states', JS)
    for i in range(0, 20, 2):
        write(bag, js, i, T0 + i * PERIOD)
    bag.commit()  # splits
    for i in range(1, 20, 2):
        write(bag, js, i, T0 + i * PERIOD)
    bag.close()
    assert len(list(path.glob('bag_*'))) == 2
    assert positions(path) == list(range(20))


def test_split_by_seconds(tmp_path):
    path = tmp_path / 'bag'
    bag = RecordingBag(path, 'sqlite3', split_seconds=1.0).open()
    js = bag.add_topic('/joint_states', JS)
    for i in range(450):  # 3 s at 150 Hz
        write(bag, js, i, T0 + i * PERIOD)
    bag.close()
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == ['bag_0.db3', 'bag_1.db3', 'bag_2.db3']
    assert [f['message_count'] for f in meta['files']] == [150, 150, 150]
    assert positions(path) == list(range(450))


def test_reindex_bag_executable(tmp_path, capsys):
    path = killed_bag(tmp_path / 'bag', 'sqlite3', n=20, committed=10)
    assert reindex_main([str(path)]) == 0
    assert '10 messages' in capsys.readouterr().out
    for bad in (tmp_path / 'nothere', tmp_path):
        assert reindex_main([str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith('reindex_bag: ')
    res = subprocess.run([str(BIN / 'reindex_bag'), '-h'], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0 and 'usage: reindex_bag BAG' in res.stdout

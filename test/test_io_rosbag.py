"""ROS 2 bags through rosbags: write/read round trips in MCAP and sqlite3, errors, rclpy compatibility."""

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from scipy.spatial.transform import Rotation

from salsa_core.io import bag_messages
from salsa_core.io.markers import LineMarker
from salsa_core.io.pointcloud2 import encode_pointcloud2
from salsa_core.io.rosbag import BagError, BagWriter, bag_topics, count_messages, read_odometry, read_pointclouds
from salsa_core.types import PointCloud

STAMP0 = 1_700_000_000.0


def _cloud(index: int, n: int = 500) -> PointCloud:
    rng = np.random.default_rng(index)
    return PointCloud(
        points=rng.uniform(-40, 40, (n, 3)).astype(np.float32).astype(np.float64),
        stamp=STAMP0 + 0.1 * index,
        frame_id="os_sensor",
        times=np.linspace(0.0, 0.1, n),
        intensity=rng.uniform(0, 100, n).astype(np.float32),
    )


def _pose(index: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("z", 0.1 * index).as_matrix()
    pose[:3, 3] = [index, 0.5 * index, 0.0]
    return pose


def _write_bag(path, storage, frames=4):
    with BagWriter(path, storage=storage) as bag:
        for index in range(frames):
            cloud = _cloud(index)
            bag.write_pointcloud("/points", cloud)
            bag.write_odometry("/odom", cloud.stamp, _pose(index), "odom", "os_sensor")
            bag.write_tf(cloud.stamp, _pose(index), "odom", "os_sensor")
        bag.write_path("/path", STAMP0 + 1, [_pose(i) for i in range(frames)], "map")
        marker = LineMarker("loops", 3, np.zeros((2, 3)), np.ones((2, 3)), (1.0, 0.0, 0.0, 0.5), "map", 0.2)
        bag.write_markers("/loops", STAMP0 + 1, [marker])
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip(tmp_path, storage):
    path = _write_bag(tmp_path / "bag", storage)
    assert bag_topics(path) == {
        "/points": "sensor_msgs/msg/PointCloud2",
        "/odom": "nav_msgs/msg/Odometry",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/path": "nav_msgs/msg/Path",
        "/loops": "visualization_msgs/msg/MarkerArray",
    }
    assert count_messages(path, "/points") == 4 and count_messages(path, "/tf") == 4
    clouds = list(read_pointclouds(path, "/points"))
    assert len(clouds) == 4
    for index, cloud in enumerate(clouds):
        expected = _cloud(index)
        np.testing.assert_array_equal(cloud.points, expected.points)
        np.testing.assert_array_equal(cloud.intensity, expected.intensity)
        np.testing.assert_allclose(cloud.times, expected.times, atol=1e-9)
        assert cloud.stamp == pytest.approx(expected.stamp, abs=1e-6) and cloud.frame_id == "os_sensor"
    odometry = read_odometry(path, "/odom")
    assert [p.stamp for p in odometry] == pytest.approx([STAMP0 + 0.1 * i for i in range(4)], abs=1e-6)
    for index, stamped in enumerate(odometry):
        np.testing.assert_allclose(stamped.T_parent_child, _pose(index), atol=1e-12)


def test_read_pointclouds_max_points(tmp_path):
    path = _write_bag(tmp_path / "bag", "mcap", frames=1)
    assert [len(c) for c in read_pointclouds(path, "/points", max_points=50)] == [50]


def test_missing_topic_lists_the_bag_topics(tmp_path):
    path = _write_bag(tmp_path / "bag", "mcap", frames=1)
    with pytest.raises(BagError, match=r"no topic '/velodyne_points'.*/odom \[nav_msgs/msg/Odometry\].*/points \[sensor_msgs/msg/PointCloud2\]"):
        read_pointclouds(path, "/velodyne_points")  # raised at the call, before iteration
    with pytest.raises(BagError, match="no topic '/nope'"):
        count_messages(path, "/nope")
    with pytest.raises(BagError, match="has type nav_msgs/msg/Odometry, expected sensor_msgs/msg/PointCloud2"):
        read_pointclouds(path, "/odom")
    with pytest.raises(BagError, match="expected nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped"):
        read_odometry(path, "/points")


def test_a_topic_recorded_with_several_types_is_refused(tmp_path):
    # BagWriter refuses a second type on a topic, so the bag is written with the rosbags Writer it wraps.
    typestore = bag_messages.jazzy_typestore()
    path = tmp_path / "mixed"
    writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    odometry = writer.add_connection("/points", bag_messages.ODOMETRY, typestore=typestore)
    clouds = writer.add_connection("/points", bag_messages.POINTCLOUD2, typestore=typestore)
    msg = bag_messages.odometry(STAMP0, _pose(1), "odom", "os_sensor")
    writer.write(odometry, 1, typestore.serialize_cdr(msg, bag_messages.ODOMETRY))
    msg = bag_messages.pointcloud2(encode_pointcloud2(_cloud(0)))
    writer.write(clouds, 2, typestore.serialize_cdr(msg, bag_messages.POINTCLOUD2))
    writer.close()
    both = "nav_msgs/msg/Odometry, sensor_msgs/msg/PointCloud2"
    assert bag_topics(path) == {"/points": both}
    assert count_messages(path, "/points") == 2
    with pytest.raises(BagError, match=rf"'/points' .* has messages of several types \({both}\), expected sensor_msgs/msg/PointCloud2"):
        read_pointclouds(path, "/points")
    with pytest.raises(BagError, match=rf"several types \({both}\), expected nav_msgs/msg/Odometry or"):
        read_odometry(path, "/points")


def test_not_a_bag(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    for path in (tmp_path, tmp_path / "notes.txt"):
        with pytest.raises(BagError, match="not a readable ROS 2 bag"):
            bag_topics(path)
    with pytest.raises(FileNotFoundError, match="missing_bag"):
        bag_topics(tmp_path / "missing_bag")


@pytest.mark.parametrize(("storage", "advice"), [("mcap", "mcap recover"), ("sqlite3", "sqlite3 .* .recover")])
def test_a_truncated_bag_is_refused_with_advice_on_recovery(tmp_path, storage, advice):
    path = _write_bag(tmp_path / "bag", storage, frames=30)
    (data_file,) = [child for child in path.iterdir() if child.suffix in (".mcap", ".db3")]
    data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])  # a recording killed half-way
    for target in (path, data_file):
        with pytest.raises(BagError, match=rf"not a readable ROS 2 bag .*truncated or corrupt.*{advice}"):
            read_pointclouds(target, "/points")


def _damage_mcap_summary(path):
    """Point the MCAP footer's summary_start (8 bytes after the footer's opcode and length, 28 bytes
    before the end) into the middle of the messages: the end magic is intact, the index is garbage."""
    data = bytearray(path.read_bytes())
    data[-28:-20] = (len(data) // 2).to_bytes(8, "little")
    path.write_bytes(bytes(data))


def _cut_inside_the_last_sqlite_page(path):
    """Drop 3000 of the last 4096-byte page, which holds only message payload: an interrupted copy that
    opens (a longer cut fails on open already) and fails once the reader reaches that page."""
    path.write_bytes(path.read_bytes()[:-3000])


@pytest.mark.parametrize(("storage", "damage", "advice"), [
    ("mcap", _damage_mcap_summary, "mcap recover"),
    ("sqlite3", _cut_inside_the_last_sqlite_page, "sqlite3 .* .recover"),
])
def test_a_damaged_storage_file_is_a_bag_error_whether_it_fails_on_open_or_part_way(tmp_path, storage, damage, advice):
    path = _write_bag(tmp_path / "bag", storage, frames=30)
    (data_file,) = [child for child in path.iterdir() if child.suffix in (".mcap", ".db3")]
    damage(data_file)
    with pytest.raises(BagError, match=rf"{path.name}.*truncated or corrupt.*{advice}"):
        list(read_pointclouds(path, "/points"))
    with pytest.raises(BagError, match=rf"{path.name}.*truncated or corrupt.*{advice}"):
        read_odometry(path, "/odom")


def test_writer_refuses_to_overwrite_unless_asked(tmp_path):
    path = _write_bag(tmp_path / "bag", "mcap", frames=2)
    with pytest.raises(BagError, match="exists; pass overwrite=True"):
        with BagWriter(path):
            pass
    with BagWriter(path, overwrite=True) as bag:
        bag.write_odometry("/odom", 5.0, np.eye(4), "odom", "base")
    assert bag_topics(path) == {"/odom": "nav_msgs/msg/Odometry"}
    keep = tmp_path / "precious"
    keep.mkdir()
    (keep / "data.txt").write_text("not a bag")
    with pytest.raises(BagError, match="not a bag"):
        with BagWriter(keep, overwrite=True):
            pass
    assert (keep / "data.txt").is_file()


def test_an_interrupted_write_leaves_the_path_as_it_was(tmp_path):
    path = _write_bag(tmp_path / "bag", "mcap", frames=2)
    before = {f.name: f.read_bytes() for f in path.iterdir()}
    with pytest.raises(KeyboardInterrupt):
        with BagWriter(path, overwrite=True) as bag:
            bag.write_odometry("/odom", 5.0, np.eye(4), "odom", "base")
            assert bag.staging.is_dir() and bag_topics(path) != {"/odom": "nav_msgs/msg/Odometry"}
            raise KeyboardInterrupt
    assert {f.name: f.read_bytes() for f in path.iterdir()} == before
    with pytest.raises(RuntimeError):
        with BagWriter(tmp_path / "new"):
            raise RuntimeError("render failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    with BagWriter(tmp_path / "runs" / "day1" / "bag") as bag:  # missing parents are made
        bag.write_odometry("/odom", 1.0, np.eye(4), "odom", "base")
    assert sorted(p.name for p in (tmp_path / "runs" / "day1").iterdir()) == ["bag"]


def test_a_killed_writers_staging_folder_is_cleared_but_foreign_files_are_kept(tmp_path):
    path = tmp_path / "bag"
    stale = tmp_path / ".bag.partial"
    (stale / "bag").mkdir(parents=True)
    (stale / "bag" / "bag.mcap").write_bytes(b"half a bag")
    with BagWriter(path) as bag:
        bag.write_odometry("/odom", 1.0, np.eye(4), "odom", "base")
    assert not stale.exists() and (path / "bag.mcap").is_file() and count_messages(path, "/odom") == 1
    stale.mkdir()
    (stale / "notes.txt").write_text("mine")
    with pytest.raises(BagError, match="not only an unfinished bag"):
        with BagWriter(tmp_path / "bag", overwrite=True):
            pass
    assert (stale / "notes.txt").is_file() and count_messages(path, "/odom") == 1


def test_writer_errors(tmp_path):
    with pytest.raises(BagError, match="storage 'zip'"):
        BagWriter(tmp_path / "b", storage="zip")
    writer = BagWriter(tmp_path / "b")
    with pytest.raises(BagError, match="not open"):
        writer.write_odometry("/odom", 1.0, np.eye(4), "odom", "base")
    with BagWriter(tmp_path / "c") as bag:
        bag.write_odometry("/odom", 1.0, np.eye(4), "odom", "base")
        with pytest.raises(BagError, match="already carries nav_msgs/msg/Odometry"):
            bag.write_path("/odom", 1.0, [np.eye(4)], "map")


def test_pose_stamped_topics_read_as_odometry(tmp_path):
    with BagWriter(tmp_path / "b", storage="sqlite3") as bag:
        for index in range(3):
            msg = bag_messages.pose_stamped(float(index + 1), _pose(index), "map")
            bag.write_message("/pose", bag_messages.POSE_STAMPED, msg, float(index + 1))
    poses = read_odometry(tmp_path / "b", "/pose")
    assert [p.stamp for p in poses] == [1.0, 2.0, 3.0]
    np.testing.assert_allclose(poses[2].T_parent_child, _pose(2), atol=1e-12)


def test_an_odometry_message_without_a_rotation_names_the_topic_and_message(tmp_path):
    with BagWriter(tmp_path / "b") as bag:
        for index in range(3):
            msg = bag_messages.odometry(float(index + 1), _pose(index), "odom", "base")
            if index == 1:  # as a driver publishes before it is initialised: all-zero orientation
                msg.pose.pose.orientation.w = 0.0
                msg.pose.pose.orientation.z = 0.0
            bag.write_message("/odom", bag_messages.ODOMETRY, msg, float(index + 1))
    with pytest.raises(BagError, match=r"'/odom' message 1 \(stamp 2\.0 s\) in .*b: quaternion .* not a finite non-zero rotation"):
        read_odometry(tmp_path / "b", "/odom")


def test_messages_deserialise_with_the_jazzy_typestore(tmp_path):
    path = _write_bag(tmp_path / "bag", "mcap", frames=2)
    typestore = bag_messages.jazzy_typestore()
    with Reader(path) as reader:
        messages = {c.topic: typestore.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()}
    tf = messages["/tf"].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "os_sensor")
    assert tf.transform.translation.x == pytest.approx(1.0)
    marker = messages["/loops"].markers[0]
    assert (marker.ns, marker.id, marker.type, marker.scale.x) == ("loops", 3, marker.LINE_LIST, 0.2)
    assert [(p.x, p.y, p.z) for p in marker.points] == [(0, 0, 0), (1, 1, 1), (0, 0, 0), (1, 1, 1)]
    assert (marker.color.r, marker.color.a) == (1.0, 0.5)
    path_msg = messages["/path"]
    assert len(path_msg.poses) == 2 and path_msg.header.frame_id == "map"
    assert path_msg.poses[1].pose.position.x == pytest.approx(1.0)


def test_rclpy_deserialises_written_messages(tmp_path):
    serialization = pytest.importorskip("rclpy.serialization", reason="rclpy not installed")
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    nav_msgs = pytest.importorskip("nav_msgs.msg")
    visualization_msgs = pytest.importorskip("visualization_msgs.msg")
    from salsa_core.io.pointcloud2 import decode_pointcloud2

    classes = {
        "/points": sensor_msgs.PointCloud2,
        "/odom": nav_msgs.Odometry,
        "/path": nav_msgs.Path,
        "/loops": visualization_msgs.MarkerArray,
    }
    path = _write_bag(tmp_path / "bag", "sqlite3", frames=2)
    seen = {}
    with Reader(path) as reader:
        for connection, _, raw in reader.messages():
            if connection.topic in classes:
                seen.setdefault(connection.topic, []).append(serialization.deserialize_message(raw, classes[connection.topic]))
    cloud = decode_pointcloud2(seen["/points"][1])
    np.testing.assert_array_equal(cloud.points, _cloud(1).points)
    odom = seen["/odom"][1]
    assert (odom.header.frame_id, odom.child_frame_id, odom.pose.pose.position.x) == ("odom", "os_sensor", 1.0)
    assert len(seen["/path"][0].poses) == 2
    assert len(seen["/loops"][0].markers[0].points) == 4


def test_line_marker_validates_its_arrays():
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        LineMarker("ns", 0, np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="rgba"):
        LineMarker("ns", 0, np.zeros((1, 3)), np.zeros((1, 3)), rgba=(2.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="width_m"):
        LineMarker("ns", 0, np.zeros((1, 3)), np.zeros((1, 3)), width_m=0.0)

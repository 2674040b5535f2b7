"""Survey bags: written bags read back (ours, rosbags and mcap_ros2) with the right types, counts
and stamps; truncated files read up to the break; missing topics are named."""

from pathlib import Path

import numpy as np
import pytest

from pv_thermal_matcher.core.errors import BagError
from pv_thermal_matcher.io.bags import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    NAV_SAT_FIX,
    QUATERNION_STAMPED,
    TOPIC_ATTITUDE,
    TOPIC_CAMERA_INFO,
    TOPIC_GNSS,
    TOPIC_IMAGE,
    TOPIC_IMAGE_COMPRESSED,
    BagReader,
    bag_topics,
    iter_bag,
    missing_topics,
    require_topics,
    write_survey_bag,
)
from pv_thermal_matcher.io.decode import (
    attitude_from_quaternion_msg,
    gnss_fix_from_msg,
    header_stamp_ns,
    image_from_compressed_msg,
    image_from_msg,
    intrinsics_from_camera_info_msg,
)
from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate


@pytest.fixture(scope='module')
def survey():
    return simulate(SurveyConfig(seed=21, flight=FlightConfig(strips=2, images_per_strip=2,
                                                              turn_images=1)))


@pytest.fixture(scope='module')
def raw_bag(survey, tmp_path_factory):
    path = tmp_path_factory.mktemp('bags') / 'survey'
    counts = write_survey_bag(survey, path)
    return path, counts


def _stamps(msgs, topic):
    return [header_stamp_ns(m.message) for m in msgs if m.topic == topic]


def test_written_bag_reads_back_with_types_counts_and_stamps(survey, raw_bag):
    path, counts = raw_bag
    assert (path / 'metadata.yaml').is_file()
    msgs = list(iter_bag(path))
    types = {m.topic: m.msgtype for m in msgs}
    assert types == {TOPIC_IMAGE: IMAGE, TOPIC_CAMERA_INFO: CAMERA_INFO, TOPIC_GNSS: NAV_SAT_FIX,
                     TOPIC_ATTITUDE: QUATERNION_STAMPED}
    assert counts[TOPIC_IMAGE] == len(survey) == 5
    assert _stamps(msgs, TOPIC_IMAGE) == survey.stamps_ns.tolist()
    assert _stamps(msgs, TOPIC_CAMERA_INFO) == survey.stamps_ns.tolist()
    assert _stamps(msgs, TOPIC_GNSS) == survey.sensors.gnss_stamps_ns.tolist()
    assert _stamps(msgs, TOPIC_ATTITUDE) == survey.sensors.attitude_stamps_ns.tolist()
    log = [m.log_time_ns for m in msgs]
    assert log == sorted(log)
    # the message contents decode to what was simulated
    first = next(m.message for m in msgs if m.topic == TOPIC_IMAGE)
    image, encoding = image_from_msg(first)
    assert encoding == 'rgb8' and np.array_equal(image, survey.frame(0).image)
    info = next(m.message for m in msgs if m.topic == TOPIC_CAMERA_INFO)
    assert intrinsics_from_camera_info_msg(info) == survey.intrinsics
    fix = gnss_fix_from_msg(next(m.message for m in msgs if m.topic == TOPIC_GNSS))
    enu = survey.enu.enu_from_geodetic(fix.latitude_deg, fix.longitude_deg, fix.altitude_m)[0]
    assert np.allclose(enu, survey.sensors.gnss_enu_m[0], atol=1e-4)
    assert fix.position_covariance_m2 is not None
    att_msg = next(m.message for m in msgs if m.topic == TOPIC_ATTITUDE)
    assert att_msg.header.frame_id == 'enu' and first.header.frame_id == 'thermal_optical'
    att = attitude_from_quaternion_msg(att_msg)
    assert np.allclose(att.enu_from_optical, survey.sensors.attitude_rot[0], atol=1e-9)


def test_rosbags_and_mcap_ros2_read_the_bag(raw_bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path, counts = raw_bag
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == counts
        conn = next(c for c in reader.connections if c.topic == TOPIC_IMAGE)
        _, _, raw = next(reader.messages(connections=[conn]))
        assert reader.deserialize(raw, conn.msgtype).width == 640
    seen: dict[str, int] = {}
    with open(path / 'survey.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == TOPIC_IMAGE:
                assert decoded.encoding == 'rgb8'
    assert seen == counts


def test_compressed_single_file_bag(survey, tmp_path):
    path = tmp_path / 'survey.mcap'
    counts = write_survey_bag(survey, path, compressed=True, single_file=True)
    assert path.is_file() and not list(tmp_path.glob('*tmp*'))
    assert counts[TOPIC_IMAGE_COMPRESSED] == len(survey)
    assert bag_topics(path)[TOPIC_IMAGE_COMPRESSED] == COMPRESSED_IMAGE
    msg = next(m.message for m in iter_bag(path, topics=[TOPIC_IMAGE_COMPRESSED]))
    assert msg.format == 'rgb8; jpeg compressed bgr8'  # image_transport's convention
    image, encoding = image_from_compressed_msg(msg)
    assert image.shape == (512, 640, 3) and encoding == 'rgb8'
    # the JPEG the renderer made is stored as it is: no second compression
    assert bytes(msg.data) == survey.frame(0).jpeg
    with pytest.raises(BagError, match='exists'):
        write_survey_bag(survey, path, single_file=True)


def test_truncated_mcap_reads_up_to_the_break(raw_bag, tmp_path):
    path, counts = raw_bag
    data = (path / 'survey.mcap').read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:int(len(data) * 0.6)])
    reader = BagReader(cut)
    msgs = list(reader)
    assert reader.truncated and 'truncated' in reader.error
    assert 0 < len(msgs) < sum(counts.values())
    log = [m.log_time_ns for m in msgs]
    assert log == sorted(log)
    with pytest.raises(BagError, match='truncated'):
        for _ in iter_bag(cut):
            pass
    assert len(list(iter_bag(cut, allow_truncated=True))) == len(msgs)


def test_zstd_chunked_bag_reads_back_also_when_truncated(survey, tmp_path):
    path = tmp_path / 'z.mcap'
    counts = write_survey_bag(survey, path, single_file=True, zstd=True)
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert {c.compression for c in chunks} == {'zstd'}
    assert sum(1 for _ in iter_bag(path)) == sum(counts.values())
    cut = tmp_path / 'zcut.mcap'
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    reader = BagReader(cut)
    assert 0 < sum(1 for _ in reader) < sum(counts.values()) and reader.truncated


def test_missing_topics_are_named(tmp_path, raw_bag):
    path, _ = raw_bag
    assert require_topics(path)[TOPIC_GNSS] == NAV_SAT_FIX
    assert missing_topics({TOPIC_GNSS: NAV_SAT_FIX}) == [
        f'{TOPIC_IMAGE} or {TOPIC_IMAGE_COMPRESSED}', TOPIC_CAMERA_INFO, TOPIC_ATTITUDE]
    with pytest.raises(BagError, match='/thermal/attitude'):
        require_topics(path, [TOPIC_GNSS, '/thermal/attitude_dji', TOPIC_ATTITUDE, '/nope'])
    with pytest.raises(BagError, match='no such bag'):
        list(iter_bag(Path(tmp_path) / 'absent.mcap'))


def test_committed_sample_bag_matches_its_truth():
    from pv_thermal_matcher.io.exports import read_cameras_csv

    root = Path(__file__).resolve().parents[2] / 'bags' / 'sample'
    topics = require_topics(root / 'survey')
    assert topics[TOPIC_IMAGE_COMPRESSED] == COMPRESSED_IMAGE
    stamps = [header_stamp_ns(m.message)
              for m in iter_bag(root / 'survey', topics=[TOPIC_IMAGE_COMPRESSED])]
    assert stamps == [r.stamp_ns for r in read_cameras_csv(root / 'truth' / 'cameras.csv')]

"""The committed sample survey with bad messages mixed in, for the live node test.

The committed bags/sample survey (14 images, 2 strips of 6 plus 2 turn images) is copied
message by message into a ROS 2 MCAP with its JPEG images as raw rgb8 sensor_msgs/Image
(~14 MB), and with these injected, each of which the node must count and survive:

* a duplicate image (same stamp, right after it) and an out-of-order image (an older stamp);
* an image whose ``step`` does not fit its data, and one with an unknown encoding;
* a NavSatFix with NaN latitude, and one with STATUS_NO_FIX;
* an extra image between two real ones whose attitude samples were removed (missing attitude).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pv_thermal_matcher.io import decode, encode
from pv_thermal_matcher.io.bags import (
    IMAGE,
    TOPIC_ATTITUDE,
    TOPIC_GNSS,
    TOPIC_IMAGE,
    TOPIC_IMAGE_COMPRESSED,
    BagMessage,
    iter_bag,
)
from pv_thermal_matcher.io.mcap_log import McapLog

MS = 1_000_000
S = 1_000_000_000
COMMITTED_SAMPLE = Path(__file__).resolve().parents[2] / 'bags' / 'sample' / 'survey'

#: What the injected messages must produce (FrameAssembler drop reasons).
EXPECTED_DROPS = {'image_duplicate': 1, 'image_out_of_order': 1, 'image_invalid': 2,
                  'fix_invalid': 2, 'attitude_out_of_tolerance': 1}


@dataclass(frozen=True)
class SampleBag:
    path: Path
    image_stamps_ns: tuple[int, ...]  # the real images, all of which must give tie points


def _stamp(msg) -> int:
    return decode.header_stamp_ns(msg)


def _raw_image(m: BagMessage) -> BagMessage:
    """A CompressedImage bag message as the raw sensor_msgs/Image a camera driver would send."""
    image, encoding = decode.image_from_compressed_msg(m.message)
    h, w = image.shape[:2]
    msg = encode.typestore().types[IMAGE](
        header=m.message.header, height=h, width=w, encoding=encoding, is_bigendian=0,
        step=image.nbytes // h, data=np.ascontiguousarray(image).reshape(-1).view(np.uint8))
    return BagMessage(TOPIC_IMAGE, m.log_time_ns, IMAGE, msg)


def write_sample_bag(directory: Path) -> SampleBag:
    """The committed bags/sample survey (14 images), raw images, bad messages injected."""
    directory.mkdir(parents=True, exist_ok=True)
    msgs = [_raw_image(m) if m.topic == TOPIC_IMAGE_COMPRESSED else m
            for m in iter_bag(COMMITTED_SAMPLE)]
    images = [m for m in msgs if m.topic == TOPIC_IMAGE]
    stamps = [_stamp(m.message) for m in images]
    # The extra image without attitude: between two real images far enough apart that removing
    # the attitude within 0.25 s of it leaves their own brackets (0.1 s tolerance) intact.
    k = next(i for i in range(3, len(stamps) - 1) if stamps[i + 1] - stamps[i] > 0.8 * S)
    gap_ns = (stamps[k] + stamps[k + 1]) // 2
    injected: list[tuple[int, str, str, object]] = []

    def inject(after_log_ns: int, topic: str, msg) -> None:
        injected.append((after_log_ns, topic, msg.__msgtype__, msg))

    img = {i: m for i, m in enumerate(images)}
    inject(img[2].log_time_ns + MS, TOPIC_IMAGE, img[2].message)  # duplicate stamp
    inject(img[3].log_time_ns + MS, TOPIC_IMAGE, img[2].message)  # out of order
    bad_step = copy.deepcopy(img[4].message)
    bad_step.step -= 1
    inject(img[4].log_time_ns + MS, TOPIC_IMAGE, bad_step)
    bad_enc = copy.deepcopy(img[5].message)
    bad_enc.encoding = 'yuv422'
    inject(img[5].log_time_ns + MS, TOPIC_IMAGE, bad_enc)
    no_att = copy.deepcopy(img[k].message)
    no_att.header.stamp = encode.time_msg(gap_ns)
    inject(gap_ns + 60 * MS, TOPIC_IMAGE, no_att)
    fixes = [m for m in msgs if m.topic == TOPIC_GNSS]
    nan_fix = copy.deepcopy(fixes[8].message)
    nan_fix.latitude = math.nan
    inject(fixes[8].log_time_ns + MS, TOPIC_GNSS, nan_fix)
    no_fix = copy.deepcopy(fixes[20].message)
    no_fix.status.status = -1
    inject(fixes[20].log_time_ns + MS, TOPIC_GNSS, no_fix)

    out = directory / 'sample.mcap'
    rows = [(m.log_time_ns, m.topic, m.msgtype, m.message) for m in msgs
            if not (m.topic == TOPIC_ATTITUDE
                    and abs(_stamp(m.message) - gap_ns) < 250 * MS)]
    rows += injected
    rows.sort(key=lambda r: r[0])
    with McapLog(out) as log:
        for log_ns, topic, typename, msg in rows:
            log.write_input(topic, typename, encode.serialize(msg, typename), log_ns)
    return SampleBag(out, tuple(stamps))


def tie_point_rows(tie_points) -> list[tuple]:
    """Comparable rows of pv_thermal_msgs/TiePoint messages: id, kind, observations, position."""
    return [(int(tp.track_id), int(tp.kind),
             tuple((o.stamp.sec * S + o.stamp.nanosec, o.u_px, o.v_px) for o in tp.observations),
             (tp.position.x, tp.position.y, tp.position.z) if tp.triangulated else None)
            for tp in tie_points]

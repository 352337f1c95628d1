"""The node's input QoS (the ``qos`` parameter) and why it is reliable by default.

A 640x480 rgb8 image is 900 KB, more than the 512 KB shared-memory segment of Fast DDS's default
profile (the publisher's segment is the one that counts), so it travels over UDP in ~15
fragments; a best-effort reader that misses one fragment, or whose socket buffer overflows while
the process is busy, loses the image. Measured on this machine, 2 x 300 images at 30 Hz between
two processes (scripts/qos_flood.py --raw): best effort received 261 + 48, reliable 300 + 300; 320x240 images
(230 KB, through shared memory) arrived complete either way. Reliable readers acknowledge from
DDS's own thread, so the history depth only has to cover stalls of the executor thread (a busy
CPU): INPUT_DEPTH images, about 2 s at 30 Hz.

A repair delays only the stream it happens on (reliable delivery is in order), so that stream's
images reach the synchroniser behind their partners. A reliable publisher can repair a sample only
while it is still in its own history, and the reader holds INPUT_DEPTH; so ``sync_queue_size``
defaults to INPUT_DEPTH too, and a partner waits as long as a repaired image can still come. With
30 (1 s), 4 + 4 of 1800 + 1800 images in one of three 60 s runs of test/test_ros_qos.py under
load lost their pair: the repair came between 1 s and the test publisher's 50 messages.
"""

from __future__ import annotations

from rclpy.qos import QoSProfile, qos_profile_sensor_data

QOS_CHOICES = ("reliable", "sensor_data")
INPUT_DEPTH = 60


def input_qos(name: str, sync_queue_size: int) -> QoSProfile:
    """The subscription profile of the image, depth and camera_info inputs: ``reliable`` (keep last
    max(sync_queue_size, INPUT_DEPTH)) or ``sensor_data`` (best effort, keep last 5)."""
    if name == "sensor_data":
        return qos_profile_sensor_data
    return QoSProfile(depth=max(sync_queue_size, INPUT_DEPTH))

"""A robot's recording through the service, one answer a tactile frame:
`python -m service.client predict-recording RECORDING --url URL --camera TOPIC --tactile TOPIC
[--slop-ms 50] [--limit N] --out OUT.parquet|OUT.mcap [--with-inputs]`.

RECORDING is a ROS 1 `.bag`, a ROS 2 bag folder (SQLite or MCAP storage) or a bare `.mcap` file,
read with rosbags (no ROS install). The camera and the tactile topic are sensor_msgs/Image (rgb8,
bgr8, rgba8, bgra8, mono8; sent as PNG) or sensor_msgs/CompressedImage (JPEG, PNG; sent as they
are). Each tactile frame is paired with the camera frame nearest to it by header stamp, if that one
is at most --slop-ms away (service.client.recordings.pairing); a tactile frame with none is
skipped and counted. Pairs go to POST /predict as they are read, with embed-dataset's load (a full
batch a request, two per engine worker in flight), so memory stays bounded.

OUT.parquet: one row a pair (`stamp_ns`, `camera_stamp_ns`, a label and a score column per head,
`embedding`). OUT.mcap: ROS 2 messages Foxglove shows without a plugin, logged at the tactile
frame's header stamp: std_msgs/String (the /predict result as JSON) on /vitapes/predictions and
std_msgs/Float32MultiArray (the embedding) on /vitapes/embedding; --with-inputs copies the two
input topics in too. The answers go into shards beside OUT first (OUT.parts/); OUT is rewritten
from itself and the shards when the run ends, stops at --limit or is interrupted (Ctrl-C), and the
same command goes on after OUT's last answer. Exits: 0 done, 1 the server failed or cannot be
reached, 2 RECORDING, a topic or OUT will not do (OUT left as it was), 130 interrupted.

Needs the `recordings` extra (pip install 'vitapes-client[recordings]'): rosbags, mcap,
mcap-ros2-support and pyarrow, imported by this command only.
"""

__all__ = ["RecordingError"]


class RecordingError(RuntimeError):
    """RECORDING, a topic, a message or OUT will not do; the message names which (the CLI exits 2)."""

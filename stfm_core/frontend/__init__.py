"""SLAM front end: persistent tracks, keyframes and odometry from any pair matcher.

`FrontEnd(matcher, FrontEndConfig())` takes frames one at a time (`process(image, stamp, K,
depth=None)`) and returns a `FrameResult` per frame: the tracked keypoints with persistent ids
(pixel and normalised coordinates, confidence), the pose relative to the current keyframe with a
`TrackingStatus` and a 6x6 covariance, and the accumulated odometry. The matcher is
any `stfm_core.matchers.PairMatcher`: `stfm_core.Matcher`, `SiftMatcher`, a peer of `load_matcher`. For a ROS
PoseWithCovariance (covariance about the parent's axes) use `covariance_in_parent_axes`.

Plugging it into a back-end loop (landmark observations for a factor graph, plus keyframe
between-factors):

>>> from stfm_core.data.sequence import render_sequence
>>> from stfm_core.frontend import FrontEnd, SiftMatcher, TrackingStatus
>>> frontend = FrontEnd(SiftMatcher())               # or FrontEnd(Matcher.from_pretrained())
>>> observations, between = {}, []                   # landmark id -> [(frame, uv)]; odometry edges
>>> for f in render_sequence(seed=0, n_frames=6):    # any source of (image, stamp, K, depth)
...     r = frontend.process(f.left, f.stamp_s, f.K, depth=f.left_depth)
...     if r.status in (TrackingStatus.LOST, TrackingStatus.LOW_PARALLAX):
...         continue                                 # no translation to add; tracking re-initialises itself
...     for track_id, uv in zip(r.tracks.ids.tolist(), r.tracks.pixels):
...         observations.setdefault(track_id, []).append((r.frame_index, uv))
...     between.append((r.keyframe_index, r.frame_index, r.T_keyframe_camera, r.covariance))
>>> r.metric_scale, len(between), max(len(obs) for obs in observations.values())
(True, 6, 5)
"""

from stfm_core.frontend.config import FrontEndConfig
from stfm_core.frontend.frontend import FrontEnd
from stfm_core.frontend.motion import covariance_in_parent_axes, published_covariance
from stfm_core.frontend.types import UNOBSERVED_VARIANCE, FrameResult, TrackingStatus, Tracks
from stfm_core.matchers import PairMatcher, SiftMatcher  # the matcher protocol and the baseline, re-exported

__all__ = ["FrontEnd", "FrontEndConfig", "FrameResult", "Tracks", "TrackingStatus", "SiftMatcher", "PairMatcher",
           "UNOBSERVED_VARIANCE", "covariance_in_parent_axes", "published_covariance"]

"""Settings of the SLAM front end: when tracking counts as lost, when a frame becomes a keyframe."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from stfm_core.errors import InputError
from stfm_core.matcher import REFINED_ONLY_SHARE


@dataclass(frozen=True)
class FrontEndConfig:
    """Thresholds of `FrontEnd`; the defaults suit 640x480-class images and the stfm matcher.

    Pixel thresholds (the ``*_px`` fields) are in the pixels where the matcher localises its
    keypoints: the image's own for SIFT and the peers, the working resolution for a
    `stfm_core.Matcher` that downscales a larger image (``resize_long_side``, ``max_pixels``).
    `FrontEnd` turns them into image pixels with `in_image_pixels`, so that a 1241x376 KITTI frame
    matched at 1006x305 gets the tolerances of the matcher's working pixels and its coarse grid's
    spacing (x1.23; also with its refined matches, which scored better on held-out drives at that
    size than with the noise thresholds left in image pixels: README, Visual odometry). Counts are
    not scaled: how many inliers make a pose trustworthy does not depend on the image's size.

    Tracking status (per frame, against the current keyframe):
        min_matches: fewer matches than this (after removing duplicates), or fewer geometric
            inliers than this, and the frame is LOST: no tracks, no pose.
        min_inliers: fewer geometric inliers than this and the pose is FEW_MATCHES (still
            estimated and reported, with its covariance, but not to be trusted blindly).
        min_parallax_px: median rotation-compensated parallax (pixels) below which two views
            without known depth cannot fix a translation: the frame is LOW_PARALLAX and gets a
            rotation-only pose. In a scale-free segment it is also the parallax at which the
            segment initialises (that frame becomes a keyframe and its tracks are triangulated).
        max_direction_std_deg: a frame below ``min_parallax_px`` still observes its translation
            when the essential matrix fixes the translation's direction to within this many
            degrees (the largest standard deviation across the baseline in its covariance, with
            at least ``min_inliers`` inliers): forward motion along a street, whose expansion no
            rotation mimics, is known after a few pixels; a sideways step, which a small rotation
            nearly mimics, is not (0 = the parallax alone decides).
        ransac_px: inlier threshold (pixels) of the essential-matrix, homography and epipolar
            checks.
        pnp_ransac_px: reprojection inlier threshold (pixels) of PnP.
        ransac_confidence: RANSAC success probability of all estimators.
        min_pnp_points: depth-backed matches needed for PnP; with fewer, two-view geometry is used.

    Keyframes (a tracked frame becomes the next keyframe when any of these fires):
        keyframe_min_overlap: its inliers fall below this fraction of the most inliers any frame
            had against the current keyframe (the views overlap less and less).
        keyframe_min_inliers: its inliers, or those of its PnP inliers that have a depth, fall
            below this count. Keep it well above min_inliers so that the switch happens while
            tracking is still VALID, and well above min_pnp_points so that a scale-free segment
            triangulates new depths before its carried ones run out (then only a rotation is left).
        keyframe_max_parallax_px: its median rotation-compensated parallax exceeds this (wide
            enough for triangulation, before the matcher has to bridge a wide baseline).

    Matches:
        refined_only_share: with a matcher that says which matches it refined at the image's full
            resolution (`stfm_core.MatchResult.refined`: `refine` ncc or corners), tracking uses
            those alone when they are at least this share of all (`stfm_core.matcher.precise_matches`):
            the others are 2-3x less precise (KITTI: median epipolar error 1.7 px against 0.56 px,
            SIFT's 0.77 px) and pull the PnP and essential-matrix poses. Below it (a pair that
            correlates poorly throughout, e.g. a strong change of light) all are used; 1 = always all.

    Track identity:
        same_point_px: a keyframe keypoint within this distance of a keypoint already seen in
            that keyframe continues its track. The stfm matcher puts keyframe keypoints on its
            coarse grid and SIFT re-detects the same positions, so a small tolerance suffices.
        carry_radius_px: when a frame becomes the keyframe, its tracks sit at refined positions
            that the next matches (on the new keyframe's grid) do not hit exactly; a new keyframe
            keypoint within this radius observes the carried track (shifted by the offset between
            the two). About half the matcher's coarse cell (8 px at the network's resolution):
            larger keeps more tracks alive across switches, but the offset is carried over a
            wider stretch of surface (wrong across depth edges).
        min_triangulation_deg: scale-free mode: tracks get a depth at a keyframe switch only if
            their two rays meet at least at this angle.
    """

    min_matches: int = 15
    min_inliers: int = 40
    min_parallax_px: float = 8.0
    ransac_px: float = 1.0
    pnp_ransac_px: float = 2.0
    ransac_confidence: float = 0.999
    min_pnp_points: int = 12
    refined_only_share: float = REFINED_ONLY_SHARE
    keyframe_min_overlap: float = 0.6
    keyframe_min_inliers: int = 80
    keyframe_max_parallax_px: float = 40.0
    same_point_px: float = 0.5
    carry_radius_px: float = 4.0
    min_triangulation_deg: float = 1.0
    max_direction_std_deg: float = 1.5

    def in_image_pixels(self, pixels_per_matcher_pixel: float) -> "FrontEndConfig":
        """A copy with every ``*_px`` threshold multiplied by ``pixels_per_matcher_pixel`` (>= 1: image
        pixels per pixel of the matcher's working resolution); itself when that is 1."""
        if pixels_per_matcher_pixel == 1.0:
            return self
        if not pixels_per_matcher_pixel >= 1.0:
            raise InputError(f"pixels_per_matcher_pixel must be >= 1, got {pixels_per_matcher_pixel!r}")
        return replace(self, **{f.name: getattr(self, f.name) * pixels_per_matcher_pixel
                                for f in fields(self) if f.name.endswith("_px")})

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise InputError(f"FrontEndConfig.{f.name} must be a number >= 0, got {value!r}")
        if self.min_matches < 5:
            raise InputError(f"FrontEndConfig.min_matches must be >= 5 (five-point solver), got {self.min_matches}")
        if self.min_pnp_points < 6:
            raise InputError(f"FrontEndConfig.min_pnp_points must be >= 6, got {self.min_pnp_points}")
        if not 0 < self.ransac_confidence < 1:
            raise InputError(f"FrontEndConfig.ransac_confidence must be in (0, 1), got {self.ransac_confidence}")
        if not self.refined_only_share <= 1:
            raise InputError(f"FrontEndConfig.refined_only_share must be in [0, 1], got {self.refined_only_share}")
        if not self.keyframe_min_overlap <= 1:
            raise InputError(f"FrontEndConfig.keyframe_min_overlap must be in [0, 1], got {self.keyframe_min_overlap}")
        if self.same_point_px > self.carry_radius_px:
            raise InputError("FrontEndConfig.same_point_px must not exceed carry_radius_px")

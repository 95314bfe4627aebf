"""The dense stage's options (:class:`DenseConfig`, ROS parameters of dense_node) and its error type."""

from __future__ import annotations

from dataclasses import dataclass, field

from wing_inspection.errors import WingInspectionError


class DenseError(WingInspectionError):
    """Dense reconstruction cannot run on the given input."""


@dataclass(frozen=True)
class DenseConfig:
    """Options of the dense stage (ROS parameters of dense_node, ``config/dense_node.yaml``)."""

    use_masks: bool = field(default=True, metadata={"help": "estimate depth inside the part masks only (paper Fig. 17b)"})
    max_image_size: int = field(default=1280, metadata={"help": "long edge the views are processed at (px; 0: as they are)"})
    num_sources: int = field(default=6, metadata={"help": "source views per reference view (>= 1)"})
    min_sources: int = field(default=2, metadata={"help": "skip a reference view with fewer usable sources"})
    min_angle_deg: float = field(default=2.0, metadata={"help": "smallest triangulation angle of a source (deg)"})
    max_angle_deg: float = field(default=40.0, metadata={"help": "largest triangulation angle of a source (deg)"})
    best_angle_deg: float = field(default=10.0, metadata={"help": "preferred triangulation angle (deg)"})
    depth_samples: int = field(default=48, metadata={"help": "planes of the coarse sweep, uniform in inverse depth"})
    levels: int = field(default=2, metadata={"help": "pyramid levels (>= 1; the coarse sweep runs on the smallest)"})
    refine_radius: int = field(default=3, metadata={"help": "per-pixel hypotheses either side on finer levels"})
    refine_iters: int = field(default=1, metadata={
        "help": "re-searches at full size around the median-smoothed surface (0: none)"})
    window: int = field(default=7, metadata={"help": "NCC window (odd, >= 3 px)"})
    masked_windows: bool = field(default=True, metadata={
        "help": "with masks, NCC windows weigh the aircraft's pixels only (no background edge across a silhouette)"})
    part_windows: bool = field(default=True, metadata={
        "help": "with masked windows, a pixel's window weighs its own part's pixels only (no second skin at a "
                "junction); each part is swept over its own sparse points' depths"})
    min_ncc: float = field(default=0.5, metadata={"help": "lowest aggregated NCC kept (-1..1)"})
    min_texture: float = field(default=1.0, metadata={"help": "lowest grey-level std in the window kept (0..255)"})
    min_detail_snr: float = field(default=2.5, metadata={
        "help": "lowest grey-level std of a window once its best ramp is removed, in units of the image noise: "
                "ramps (shading, highlight flanks) match at any depth (0: off)"})
    detail_order: int = field(default=1, metadata={
        "help": "the ramp min_detail_snr removes: 1 linear, 2 quadratic"})
    fill_radius_px: int = field(default=32, metadata={
        "help": "fill depth holes up to this far from measured pixels, inside one part (px; 0: off)"})
    fill_order: int = field(default=2, metadata={"help": "hole fill model of inverse depth: 1 plane, 2 quadratic"})
    fill_max_residual: float = field(default=0.008, metadata={
        "help": "refuse a fill whose fit residual exceeds this share of the depth"})
    fill_max_offcentre: float = field(default=0.5, metadata={
        "help": "refuse a fill whose support's centroid lies farther than this share of the radius (extrapolation)"})
    fill_from_confirmed: bool = field(default=True, metadata={
        "help": "fill before fusion from the measured depths other views confirm (false: at depth computation "
                "from every measured depth)"})
    fill_support_views: int = field(default=2, metadata={
        "help": "other views' measured depths that must confirm a depth a fill rests on"})
    fill_support_ratio: float = field(default=0.4, metadata={
        "help": "... and that share of the check views holding an unoccluded measured depth there (0..1)"})
    fill_confirm_fills: bool = field(default=True, metadata={
        "help": "let other views' filled depths confirm a filled depth (false: measured depths only)"})
    hull_fill: bool = field(default=True, metadata={
        "help": "fill what holes remain from the visual hull of the masks where it meets the hole's confirmed rim"})
    hull_max_outside: int = field(default=2, metadata={
        "help": "views whose mask may miss a point still inside the hull (clutter, mask errors)"})
    hull_search_rel: float = field(default=0.06, metadata={
        "help": "the hull is searched within this share of the depth around the nearest confirmed depth"})
    hull_rim_rel: float = field(default=0.003, metadata={
        "help": "largest median gap between the hull and a hole's confirmed rim (share of the depth)"})
    min_consistent: int = field(default=3, metadata={"help": "other views' depth maps that must agree with a depth"})
    min_consistent_ratio: float = field(default=0.6, metadata={
        "help": "share of the check views holding an unoccluded depth there that must agree (0..1)"})
    check_views: int = field(default=12, metadata={
        "help": "views asked to confirm a depth: the sources, then the next best overlapping ones"})
    check_max_angle_deg: float = field(default=70.0, metadata={
        "help": "largest angle between a view and the views that may confirm its depths (deg)"})
    geo_px: float = field(default=2.0, metadata={"help": "reprojection tolerance of the consistency check (px)"})
    geo_rel_depth: float = field(default=0.003, metadata={
        "help": "relative depth tolerance of the check where geo_depth_gsd is 0"})
    geo_depth_gsd: float = field(default=1.25, metadata={
        "help": "depth tolerance of the check in ground sample distances (depth / focal px; 0: geo_rel_depth)"})
    occlusion_gap_rel: float = field(default=0.05, metadata={
        "help": "a check view's surface this share of the depth in front of a point, facing it, disagrees "
                "(a highlight's mirror image behind a shiny skin; 0: off)"})
    voxel_m: float = field(default=0.0, metadata={"help": "fusion voxel (m); 0: the median ground sample distance"})
    fuse_measured_first: bool = field(default=True, metadata={
        "help": "a measured depth's point averages measured depths only, and a voxel holding measured points is "
                "their mean alone (false: fills and measurements are averaged together)"})
    mask_erode_px: int = field(default=2, metadata={"help": "shrink the masks by this much (px)"})
    min_views: int = field(default=3, metadata={"help": "drop fused points seen by fewer views"})
    outlier_neighbors: int = field(default=6, metadata={
        "help": "drop fused points with fewer neighbours within 3 voxels (0: off)"})
    min_mask_pixels: int = field(default=400, metadata={"help": "skip a view whose mask has fewer pixels"})
    depth_margin: float = field(default=0.15, metadata={"help": "widen the sparse points' depth range by this share"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})
    threads: int = field(default=0, metadata={
        "help": "torch CPU threads (0: torch's default); on CPU that many views are worked on at a time"})

"""Module 5: dense multi-view stereo inside the part masks, on CPU (torch; the same code runs on CUDA).

The paper runs CMVS/PMVS restricted to the Mask R-CNN regions; COLMAP's PatchMatch needs CUDA, so this is an
MVS of its own, written for a laptop CPU. One module per concern:

- :mod:`.views`: views undistorted to a pinhole camera and scaled (:func:`prepare_view`), with their part mask;
  depth maps and normals.
- :mod:`.sources`: per reference view, the ``num_sources`` views with the best product of overlap and a
  preference for a ~10 degree triangulation angle (COLMAP/MVSNet style), the check views, the depth range.
- :mod:`.sweep`: coarse-to-fine plane sweep per part; :mod:`.ncc` its zero-mean NCC kernels (windows weigh the
  aircraft's, or the part's, pixels only); :mod:`.texture` the gates that refuse ramp-only windows.
- :mod:`.holes`: holes (plain paint between seams) filled from local quadratic fits of inverse depth through
  the measured depths other views confirm; :mod:`.hull`: what stays empty takes the visual hull of the masks
  where the hull meets the hole's confirmed rim (the untextured belly).
- :mod:`.consistency`: a depth survives if enough check views reproject onto it (``geo_px``,
  ``geo_depth_gsd``); its point is the mean of the agreeing back-projections (measured ones first).
- :mod:`.fusion`: one point per voxel (auto: the ground sample distance) with mean colour and normal, the
  majority part label and the number of views; measured points before fills.
- :mod:`.photometric`: where the drones carry a lamp, the shape of plain skin from its shading (normals per
  surface sample, integrated into the fused surface); ``PhotometricConfig``, off by default.
- :mod:`.reframe`: following a pose solver that keeps refining (a live flight).
- :mod:`.reconstructor`: :class:`DenseReconstructor` (incremental) and :func:`dense_reconstruct` (a batch).
"""

from wing_inspection.core.dense.config import DenseConfig, DenseError
from wing_inspection.core.dense.holes import fill_depth_holes
from wing_inspection.core.dense.photometric import PhotometricConfig
from wing_inspection.core.dense.reconstructor import DenseReconstructor, dense_reconstruct
from wing_inspection.core.dense.views import DenseResult, DenseView, DepthMap, prepare_view

__all__ = ["DenseConfig", "DenseError", "DenseReconstructor", "DenseResult", "DenseView", "DepthMap",
           "PhotometricConfig", "dense_reconstruct", "fill_depth_holes", "prepare_view"]

"""Features of decoded deflectometric fields (seed §4.1-4.3).

Geometric features from the normal field (inclination, curvature), reflectance features
(reflectance sum, fringe modulation), and homogeneity statistics (AR-model residuals,
local binary patterns, co-occurrence/Haralick features), as dense maps and per-tile
matrices under a versioned :class:`FeatureSpec`. Nothing here needs Mitsuba.
"""

from .ar import ARModel, ar_residual, fit_ar, local_contrast, local_energy, neighbourhood
from .curvature import Curvature, curvature, curvature_scales
from .extract import (FAMILIES, FEATURES_VERSION, FeatureMaps, FeatureSpec, TileFeatures, extract, feature_maps,
                      robust_z, tile_features)
from .inclination import Inclination, inclination
from .reference import ReferencePattern, RingDescriptor, ring_descriptor
from .texture import GLCM_PROPERTIES, glcm_properties, glcm_tiles, lbp_histograms, quantize

_TRANSFORMERS = ("FamilySelector", "ReferenceDistance", "RobustZScaler")


def __getattr__(name):
    # The scikit-learn transformers are for offline pipelines; importing sklearn.base
    # costs an inline process ~0.8 s at start, so they load on first use.
    if name in _TRANSFORMERS:
        from . import transformers

        return getattr(transformers, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ARModel", "Curvature", "FAMILIES", "FEATURES_VERSION", "FamilySelector", "FeatureMaps", "FeatureSpec",
    "GLCM_PROPERTIES", "Inclination", "ReferenceDistance", "ReferencePattern", "RingDescriptor", "RobustZScaler",
    "TileFeatures", "ar_residual", "curvature", "curvature_scales", "extract", "feature_maps", "fit_ar",
    "glcm_properties", "glcm_tiles", "inclination", "lbp_histograms", "local_contrast", "local_energy",
    "neighbourhood", "quantize", "ring_descriptor", "robust_z", "tile_features",
]

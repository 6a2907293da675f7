from ._ar import ARModel, ar_residual, fit_ar, local_contrast, local_energy, neighbourhood
from ._curvature import Curvature, curvature, curvature_scales
from ._extraction import (FAMILIES, FEATURES_VERSION, FeatureMaps, FeatureSpec, TileFeatures, extract, feature_maps,
                          localised_score_map,
                          robust_z, tile_features)
from ._inclination import Inclination, inclination
from ._matched import matched_filter_z
from ._reference import ReferencePattern, RingDescriptor, ring_descriptor
from ._texture import GLCM_PROPERTIES, glcm_properties, glcm_tiles, lbp_histograms, quantize
from ._transformers import FamilySelector, ReferenceDistance, RobustZScaler

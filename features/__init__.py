"""Features of decoded deflectometric fields (seed §4.1-4.3).

Geometric features from the normal field (inclination, curvature), reflectance features
(reflectance sum, fringe modulation), and homogeneity statistics (AR-model residuals,
local binary patterns, co-occurrence/Haralick features), as dense maps and per-tile
matrices under a versioned :class:`FeatureSpec`. Nothing here needs Mitsuba.

One private module per family, re-exported here and loaded on first use (``__init__.pyi``):
the scikit-learn transformers are for offline pipelines, and importing ``sklearn.base``
would cost an inline process ~0.8 s at start.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach_stub(__name__, __file__)

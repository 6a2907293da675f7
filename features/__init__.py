"""Features of decoded deflectometric fields: inclination, curvature, AR residuals, LBP,
co-occurrence and reflectance (``defectkit.features``)."""

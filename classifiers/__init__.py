"""Homogeneity classifiers: RBF-SVMs and reference distances, run as ONNX
(``defectkit.classifiers``)."""

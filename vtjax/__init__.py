"""vtjax: action-conditioned visuo-tactile prediction in JAX.

A functional reimplementation of Li & Thuruthel (2024): CDNA video prediction (Finn et al. 2016)
extended with per-modality ConvLSTM encoders and a ConvLSTM + CBAM fusion module.
"""

__version__ = "0.1.0"

"""The SINDy identify kind: sparse identification with control (SINDy-with-control), its term
libraries, Gram-matrix regressions, contraction constraints, actuator lags, refinement on
free-run error and the fitted model. Importing it registers ``kind = "sindy"``."""

from tmscal.identify.sindy import pipeline  # noqa: F401  (registers the kind)

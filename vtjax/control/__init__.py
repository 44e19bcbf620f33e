"""Visual-foresight model-predictive control with vtjax's predictors (docs/control.md)."""

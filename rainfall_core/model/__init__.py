"""The probabilistic hierarchical rainfall model (paper Sec. III).

Public API::

    from rainfall_core.model import MixtureOfExperts, save_model, load_model
    model = MixtureOfExperts(depth=2, thresholds=[20, 10, 40]).fit(X, y, feature_names=names)
    post = model.posterior(X_new)       # gate_probs, expert_weights, prediction, error_prob, pdf()
    save_model(model, "model.rfm")
"""

from rainfall_core.model.basis import PolynomialBasis
from rainfall_core.model.mixture import window_bounds
from rainfall_core.model.modelfile import FORMAT_VERSION, MODEL_EXTENSION, load_model, read_model_metadata, save_model
from rainfall_core.model.moe import ExpertNode, GateNode, MixtureOfExperts, ProgressCallback, support_of
from rainfall_core.model.posterior import MixturePosterior
from rainfall_core.model.settings import ModelConfig, load_model_config
from rainfall_core.model.tree import PRESETS, default_thresholds, validate_thresholds
from rainfall_core.model.vb_linear import VBLinearRegression
from rainfall_core.model.vb_logistic import VBLogisticRegression

__all__ = [
    "FORMAT_VERSION", "MODEL_EXTENSION", "PRESETS", "ExpertNode", "GateNode", "MixtureOfExperts", "MixturePosterior",
    "ModelConfig",
    "PolynomialBasis", "ProgressCallback", "VBLinearRegression", "VBLogisticRegression", "default_thresholds",
    "load_model", "load_model_config", "read_model_metadata", "save_model", "support_of", "validate_thresholds",
    "window_bounds",
]

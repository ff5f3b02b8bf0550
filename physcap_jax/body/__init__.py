"""Body models (thesis tables 3.2, 3.3), pose vectors and kinematics."""

from physcap_jax.body.models import BODY_MODELS, BodyModel, get_body_model

__all__ = ["BODY_MODELS", "BodyModel", "get_body_model"]

"""DecisionNCE pretraining of the visual tower (the text tower stays frozen)."""

from robomutual.pretrain.losses import decisionnce_p_loss, decisionnce_t_loss

__all__ = ["decisionnce_p_loss", "decisionnce_t_loss"]

"""Text and visual towers and the multimodal encoder that pairs them."""

from robomutual.encoders.identity import EncoderIdentity, weights_checksum
from robomutual.encoders.multimodal import EncoderConfig, MultimodalEncoder

__all__ = ["EncoderConfig", "EncoderIdentity", "MultimodalEncoder", "weights_checksum"]

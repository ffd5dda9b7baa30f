"""Text and visual towers and the multimodal encoder that pairs them."""

from robomutual.encoders.identity import EncoderIdentity, weights_checksum

__all__ = ["EncoderIdentity", "weights_checksum"]

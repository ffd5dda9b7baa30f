"""The Robo-MUTUAL policy: FiLM ResNet over two views + residual-MLP diffusion over action chunks."""

from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.inference import Policy, TextPrompt, VisualPrompt
from robomutual.policy.modeling import RoboMutualPolicy

__all__ = ["Policy", "PolicyConfig", "RoboMutualPolicy", "TextPrompt", "VisualPrompt"]

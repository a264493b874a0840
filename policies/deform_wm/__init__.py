"""deform_wm: ViT latent-dynamics world model + CEM planner as a LeRobot policy.

Importing this package registers the policy type ``deform_wm`` with LeRobot
(``--policy.discover_packages_path=policies.deform_wm``)."""

from .configuration_deform_wm import DeformWMConfig

__all__ = ["DeformWMConfig"]

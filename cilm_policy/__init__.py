"""The LEMURS policy as a LeRobot policy (type ``lemurs``), its curriculum, metrics and evaluation.

Importing this package registers the policy with LeRobot, so that
``lerobot-train --policy.discover_packages_path=cilm_policy --policy.type=lemurs`` finds it.
"""

from cilm_policy.configuration_lemurs import LEMURSConfig
from cilm_policy.modeling_lemurs import LEMURSPolicy
from cilm_policy.processor_lemurs import make_lemurs_pre_post_processors

__all__ = ["LEMURSConfig", "LEMURSPolicy", "make_lemurs_pre_post_processors"]

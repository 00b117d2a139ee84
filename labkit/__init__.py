"""labkit: a course lab on language-conditioned imitation learning for robotic manipulation.

Each stage of the lab lives in one module; its public names are re-exported here.
"""

from labkit.catalog import Instruction, InstructionError, parse_instruction
from labkit.env import ActionError, PutInEnv

__all__ = ["ActionError", "Instruction", "InstructionError", "PutInEnv", "parse_instruction"]
__version__ = "0.1.0"


def _register() -> None:
    import gymnasium

    if "labkit/PutIn-v0" not in gymnasium.registry:
        gymnasium.register(id="labkit/PutIn-v0", entry_point="labkit.env:PutInEnv")


_register()

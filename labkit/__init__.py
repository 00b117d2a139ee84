"""labkit: a course lab on language-conditioned imitation learning for robotic manipulation.

Each stage of the lab lives in one module; its public names are re-exported here.
"""

from labkit.catalog import Instruction, InstructionError, parse_instruction
from labkit.env import ActionError, PutInEnv
from labkit.oracle import Oracle

__all__ = ["ActionError", "Instruction", "InstructionError", "PutInEnv", "parse_instruction",
           "InstructionPanel", "RolloutReplay",
           "Oracle", "collect_demos", "DemoDataset", "ObjectEmbedding", "stack_frames", "LanguageEncoder",
           "Policy", "load_policy", "train", "evaluate"]
__version__ = "0.8.0"


def _register() -> None:
    import gymnasium

    if "labkit/PutIn-v0" not in gymnasium.registry:
        gymnasium.register(id="labkit/PutIn-v0", entry_point="labkit.env:PutInEnv")


_register()

#: Names imported on first use: labkit.dataset needs torch, which `import labkit` (and every
#: collection worker process) should not pay for (about 450 MiB and a second per process).
_LAZY = {"collect_demos": "labkit.dataset", "DemoDataset": "labkit.dataset",
         "InstructionPanel": "labkit.widgets", "RolloutReplay": "labkit.widgets",  # ipywidgets, only when used
         "ObjectEmbedding": "labkit.embedding", "stack_frames": "labkit.stacking",
         "LanguageEncoder": "labkit.language", "Policy": "labkit.policy", "load_policy": "labkit.checkpoints",
         "train": "labkit.training", "evaluate": "labkit.evaluation"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'labkit' has no attribute {name!r}")

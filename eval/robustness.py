"""The four robustness axes of paper Table V, from LIBERO-PRO's own task files.

Each axis replaces a task's LIBERO task file (BDDL) and its 50 fixed init states with
LIBERO-PRO's (Zhou et al., arXiv:2510.03827; vendored in ``data/libero_pro_tasks.zip``,
see ``data/README.md``):

- ``language``: the paraphrased ``(:language ...)`` of ``<suite>_lan``; scene unchanged.
- ``object``: ``<suite>_object`` swaps object categories for recoloured / resized ones
  (``black_bowl`` for ``akita_black_bowl``, ``yellow_plate`` for ``plate``, ...); the
  instruction stays the base one.
- ``position``: ``<suite>_swap`` exchanges the placements of objects of interest; the new
  placements live in its init states, which the env sets at every reset; the instruction
  stays the base one.
- ``task``: ``<suite>_task`` redefines the goal (and so what success means) and states
  the new instruction.

Trap: LIBERO derives ``task.language`` from the task's *file name*, which LIBERO-PRO
keeps, so ``task.language`` is still the original instruction. For the language and task
axes the instruction given to the policy is read from the variant's task file instead
(``bddl_language``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dvla.eval.tasks import EpisodeSpec, bddl_language, with_variant

# --variant name -> LIBERO-PRO folder suffix.
AXES = {"language": "lan", "object": "object", "position": "swap", "task": "task"}
LANGUAGE_AXES = ("language", "task")
TASK_FILES = Path(__file__).parent / "data" / "libero_pro_tasks.zip"

# LIBERO-PRO's object-axis categories that hf-libero does not register, and the LIBERO
# category each one copies its class from (rotation, articulation ranges, sites): read
# off LIBERO-PRO's envs/objects/*.py, where each is a copy of that class with new assets.
APPEARANCE_BASES = {
    "black_bowl": "akita_black_bowl",
    "bigger_akita_black_bowl": "akita_black_bowl",
    "red_basket": "basket",
    "yellow_plate": "plate",
    "bigger_alphabet_soup": "alphabet_soup",
    "blue_ketchup": "ketchup",
    "green_bbq_sauce": "bbq_sauce",
    "green_butter": "butter",
    "green_chocolate_pudding": "chocolate_pudding",
    "red_cream_cheese": "cream_cheese",
    "red_salad_dressing": "salad_dressing",
    "yellow_milk": "milk",
    "yellow_tomato_sauce": "tomato_sauce",
    "brown_rack": "wooden_two_layer_shelf",
    "white_bottle": "wine_bottle",
    "yellow_moka_pot": "moka_pot",
    "yellow_cabinet": "white_cabinet",
    "yellow_stove": "flat_stove",
}
# Where LIBERO-PRO's class differs from its base: (rotation, rotation_axis). These only
# steer LIBERO's placement sampler, which the fixed init states then override.
_HALF_PI = 1.5707963267948966
APPEARANCE_ROTATIONS = {
    "blue_ketchup": ((_HALF_PI, _HALF_PI), "z"),
    "yellow_milk": ((_HALF_PI, _HALF_PI), "z"),
}


def task_files_root(home: Path | None = None) -> Path:
    """The vendored LIBERO-PRO files, unpacked once into a dvla-owned directory."""
    from dvla.eval.libero_setup import dvla_libero_home

    digest = hashlib.sha256(TASK_FILES.read_bytes()).hexdigest()[:16]
    root = (home or dvla_libero_home()) / f"libero_pro-{digest}"
    if (root / "LICENSE").is_file():
        return root
    tmp = root.with_name(f"{root.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    with zipfile.ZipFile(TASK_FILES) as z:
        z.extractall(tmp)
    try:
        tmp.rename(root)
    except OSError:  # another process unpacked it first
        shutil.rmtree(tmp, ignore_errors=True)
    return root


def variant_spec(spec: EpisodeSpec, variant: str, root: Path) -> EpisodeSpec:
    """``spec`` with LIBERO-PRO's task file, init states and instruction of ``variant``."""
    if spec.bddl_file is None:
        raise ValueError(f"{spec.suite}:{spec.task_id} has no task file to perturb")
    folder = f"{spec.suite}_{AXES[variant]}"
    name = Path(spec.bddl_file).name
    bddl = root / "bddl_files" / folder / name
    init = root / "init_files" / folder / f"{Path(name).stem}.pruned_init.npz"
    if not bddl.is_file() or not init.is_file():
        raise FileNotFoundError(
            f"LIBERO-PRO has no {variant} variant of {spec.suite} task "
            f"{name} (looked for {bddl} and {init})"
        )
    # Only the language and task axes change what the policy is told. Every LIBERO task
    # file (the originals too) states a wording of its own ("Pick the akita black bowl
    # ..."), unlike the file-name instruction the policy was trained on, so the object and
    # position axes keep the base instruction: each axis perturbs one thing.
    instruction = bddl_language(bddl) if variant in LANGUAGE_AXES else spec.instruction
    return with_variant(
        spec, variant, bddl_file=str(bddl), init_states_file=str(init), instruction=instruction
    )


def apply_variant(specs: Sequence[EpisodeSpec], variant: str) -> list[EpisodeSpec]:
    if variant == "base":
        return list(specs)
    if variant not in AXES:
        raise ValueError(f"unknown variant {variant!r}; valid: base, {', '.join(AXES)}")
    root = task_files_root()
    return [variant_spec(s, variant, root) for s in specs]


def _camel(key: str) -> str:
    return "".join(part.capitalize() for part in key.split("_"))


def register_appearance_objects() -> list[str]:
    """Register LIBERO-PRO's new object categories in hf-libero (in this process).

    Each is a subclass of its LIBERO base class that loads the new category's assets from
    the same asset family (the asset packages hold them). Returns the keys added.
    """
    import libero.libero.envs.objects  # noqa: F401  (fills OBJECTS_DICT)
    from libero.libero.envs.base_object import OBJECTS_DICT

    added = []
    for key, base_key in APPEARANCE_BASES.items():
        if key not in OBJECTS_DICT:
            # The class name is what LIBERO derives category_name from.
            OBJECTS_DICT[key] = type(
                _camel(key),
                (OBJECTS_DICT[base_key],),
                {"__init__": _appearance_init(key, OBJECTS_DICT[base_key])},
            )
            added.append(key)
    return added


def _appearance_init(key: str, base: type) -> Any:
    rotation = APPEARANCE_ROTATIONS.get(key)

    def __init__(self: Any, name: str = key, obj_name: str = key) -> None:
        base.__init__(self, name=name, obj_name=obj_name)  # type: ignore[misc]
        if rotation is not None:
            self.rotation, self.rotation_axis = rotation

    return __init__

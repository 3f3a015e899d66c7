"""Plants: one module per plant, and a registry by name."""

from iblf_jax.errors import IblfError
from iblf_jax.plants.base import Plant
from iblf_jax.plants.case1 import CASE1
from iblf_jax.plants.manipulator import MANIPULATOR
from iblf_jax.references import is_reference, load

PLANTS: dict[str, Plant] = {CASE1.name: CASE1, MANIPULATOR.name: MANIPULATOR}
BUILTIN = dict(PLANTS)


def register(plant: Plant) -> Plant:
    """Make a user-defined plant available to configs as `plant = "NAME"` (a plant
    registered under the same name before is replaced; a built-in plant's name is refused)."""
    if not isinstance(plant, Plant):
        raise IblfError(f"register({plant!r}): a {type(plant).__name__}, not an iblf_jax.Plant")
    if plant.name in BUILTIN and plant is not BUILTIN[plant.name]:
        raise IblfError(
            f"register: plant name {plant.name!r} is a built-in plant's; give yours another name"
        )
    PLANTS[plant.name] = plant
    return plant


def get_plant(name: str) -> Plant:
    """The plant registered as `name` (`case1`, `manipulator`, or one `register`ed), or
    the `Plant` object a reference `"package.module:NAME"` names (`iblf_jax.references`)."""
    if is_reference(name):
        plant = load(name, "plant")
        if not isinstance(plant, Plant):
            raise IblfError(f"plant = {name!r} is a {type(plant).__name__}, not an iblf_jax.Plant")
        return plant
    try:
        return PLANTS[name]
    except KeyError:
        raise IblfError(
            f"plant = {name!r} is not a known plant; known: {', '.join(sorted(PLANTS))}"
        ) from None


__all__ = ["CASE1", "MANIPULATOR", "PLANTS", "Plant", "get_plant", "register"]

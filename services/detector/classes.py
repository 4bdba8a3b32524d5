"""Class lists and the URPC name table.

Trepang's detector classes are the three organisms of paper 002:
``sea_cucumber``, ``sea_urchin`` and ``scallop``. The URPC dataset (the paper's
data, PASCAL VOC format) names them ``holothurian``, ``echinus`` and ``scallop``
and also labels ``starfish`` and ``waterweeds``; :data:`URPC_NAME_TABLE` maps
every name we know to a Trepang class, or to ``None`` for a class we do not
detect (those objects are skipped and counted, never silently relabelled).
"""

from __future__ import annotations

DEFAULT_CLASSES: tuple[str, ...] = ("sea_cucumber", "sea_urchin", "scallop")

# Lower-cased annotation name -> Trepang class (None: known but not detected).
URPC_NAME_TABLE: dict[str, str | None] = {
    "holothurian": "sea_cucumber",
    "holothurians": "sea_cucumber",
    "sea_cucumber": "sea_cucumber",
    "sea cucumber": "sea_cucumber",
    "seacucumber": "sea_cucumber",
    "trepang": "sea_cucumber",
    "echinus": "sea_urchin",
    "sea_urchin": "sea_urchin",
    "sea urchin": "sea_urchin",
    "seaurchin": "sea_urchin",
    "urchin": "sea_urchin",
    "scallop": "scallop",
    "scallops": "scallop",
    "starfish": "starfish",
    "waterweeds": None,
    "waterweed": None,
}


def map_name(name: str, classes: tuple[str, ...] | list[str],
             table: dict[str, str | None] | None = None) -> str | None:
    """The class of an annotation name, or None when it is not one of ``classes``.

    A name that is already one of ``classes`` maps to itself; otherwise the table
    decides (so ``starfish`` is kept when a user's class list includes it)."""
    key = name.strip().lower()
    if key in classes:
        return key
    mapped = (URPC_NAME_TABLE if table is None else table).get(key)
    return mapped if mapped in classes else None

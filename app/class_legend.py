"""A class map as the review page shows it: the legend and the colour of every raw id."""

from __future__ import annotations

from typing import Any

from models.classmap import ClassMap


def class_legend(cmap: ClassMap) -> dict[str, Any]:
    """The map's classes for the page: training classes in order (the legend and the
    classes a correction may assign), and name + RGB of every raw id (the colour table).

    The SemanticKITTI YAML stores ``color_map`` as BGR (OpenCV order); we return RGB."""
    colours = {raw: [int(r), int(g), int(b)] for raw, (b, g, r) in cmap.color_map.items()}
    grey = [128, 128, 128]
    classes = [
        {
            "train_id": t,
            "raw_id": raw,
            "name": cmap.labels.get(raw, f"class-{t}"),
            "color": colours.get(raw, grey),
            "ignored": t in cmap.ignore,
        }
        for t, raw in sorted(cmap.learning_map_inv.items())
    ]
    raw_ids = sorted(set(cmap.labels) | set(cmap.color_map))
    table = [
        {
            "raw_id": r,
            "name": cmap.labels.get(r, f"unknown-{r}"),
            "color": colours.get(r, grey),
            "train_id": cmap.learning_map.get(r),
        }
        for r in raw_ids
    ]
    return {"name": cmap.name, "classes": classes, "raw": table}

"""How far an image lies from the areas a model was trained on: ground distance and colour distance (pure).

A model trained on chips records its training areas (:mod:`geonav.pipeline.train_context`): a name, a
footprint (GeoJSON polygon, EPSG:4326) and the mean and standard deviation of each band of its images'
valid pixels. For a new image:

* **ground distance**: the great-circle distance in km from the image's centre to the nearest point of
  each area's footprint (0 inside it);
* **colour distance**: ``max_b |mean_image,b - mean_area,b| / std_area,b``, the largest shift of a band's
  mean in units of the area's spread of that band (0: the same average colour; 1: one standard deviation
  away in some band).

The image is **far** from the training data when, for every area, the ground distance exceeds
:data:`FAR_KM` *and* the colour distance exceeds :data:`FAR_COLOUR`: another region whose images also look
different, where a model is usually less accurate than on its own areas (the cross-area tables of
docs/guide-training.md). Either alone is common and harmless (a neighbouring tile; another season of the
same area).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["FAR_KM", "FAR_COLOUR", "AreaDistance", "area_distances", "far_note"]

FAR_KM = 50.0
FAR_COLOUR = 1.0
_EARTH_KM = 6371.0088


@dataclass(frozen=True)
class AreaDistance:
    name: str
    km: float
    colour: float


def _haversine_km(lon1, lat1, lon2, lat2) -> np.ndarray:
    lon1, lat1, lon2, lat2 = (np.radians(np.asarray(v, dtype=np.float64)) for v in (lon1, lat1, lon2, lat2))
    a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return 2 * _EARTH_KM * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


def area_distances(areas: Sequence[dict], centre_lonlat: tuple[float, float], mean: Sequence[float]) -> list[AreaDistance]:
    """Ground and colour distance of an image (its centre, its band means) to every training area.

    Examples
    --------
    >>> area = {"name": "a", "footprint": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]},
    ...         "mean": [100.0, 100.0], "std": [20.0, 20.0]}
    >>> d = area_distances([area], (0.5, 0.5), [110.0, 140.0])[0]
    >>> (round(d.km, 1), d.colour)
    (0.0, 2.0)
    >>> round(area_distances([area], (2.0, 0.5), [100.0, 100.0])[0].km)
    111
    """
    from shapely.geometry import Point, shape
    from shapely.ops import nearest_points
    out = []
    lon, lat = centre_lonlat
    for a in areas:
        geom = shape(a["footprint"])
        p = Point(lon, lat)
        if geom.covers(p):
            km = 0.0
        else:
            near = nearest_points(geom, p)[0]
            km = float(_haversine_km(lon, lat, near.x, near.y))
        m, s = np.asarray(a["mean"], float), np.maximum(np.asarray(a["std"], float), 1e-6)
        img = np.asarray(mean, float)
        colour = float(np.max(np.abs(img[:m.size] - m) / s)) if img.size >= m.size else float("nan")
        out.append(AreaDistance(str(a["name"]), km, colour))
    return out


def far_note(distances: Sequence[AreaDistance], *, image: str, model: str) -> str | None:
    """The warning for an image far from every training area (see the module docstring), or None."""
    if not distances or not all(d.km > FAR_KM and d.colour > FAR_COLOUR for d in distances):
        return None
    near = min(distances, key=lambda d: d.km)
    return (f"{image} lies {near.km:,.0f} km from the nearest area {model} was trained on ({near.name}) and its colours "
            f"differ from every training area's (by {min(d.colour for d in distances):.1f} standard deviations or "
            f"more): expect lower accuracy; calibrate the model on a few hundred labelled pixels of this area "
            f"('lrnav-geo calibrate' with `max_patterns` 500) or fine-tune it ('lrnav-geo update')")

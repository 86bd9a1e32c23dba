"""One number format per unit, for every table and line the commands print (and the progress counts).

Tables carry the unit in the header (``length m``) and the bare number in the cell; prose carries both
(``1,258.3 m``). Thousands are grouped with a comma, never written with an exponent; each unit has one
precision, whatever the size of the number:

==========  ==================  ============================================
unit        function            example
==========  ==================  ============================================
m           :func:`metres`      ``1,258.3``  (0.1 m)
km          :func:`km`          ``12.35``    (10 m)
s           :func:`seconds`     ``0.7``      (0.1 s)
min         :func:`minutes`     ``12.9``     (0.1 min)
%           :func:`percent`     ``12.3%``    (a share 0..1 in, 0.1 % out)
cost        :func:`cost`        ``38,911.5`` (cost per metre x metres; 0.1)
kJ          :func:`kilojoules`  ``310.2``    (0.1 kJ)
km²         :func:`km2`         ``1.035``    (0.001 km², 1,000 m²)
MB          :func:`megabytes`   ``12.5``     (0.1 MB)
count       :func:`count`       ``13,000``   (whole numbers)
==========  ==================  ============================================
"""
from __future__ import annotations

import math

__all__ = ["metres", "km", "seconds", "minutes", "percent", "cost", "kilojoules", "km2", "megabytes", "count",
           "size_px", "fixed", "progress_number", "ROUTE_HEADERS", "route_row", "battery_line"]

#: The route table's headers, the same in ``route``, ``estimate`` and ``demo``.
ROUTE_HEADERS = ("leg", "length m", "cost", "time min", "energy kJ", "low-confidence", "high-cost")


def fixed(v, decimals: int) -> str:
    """``v`` with ``decimals`` decimals and thousands grouped (``n/a`` for None, NaN or inf)."""
    if v is None:
        return "n/a"
    v = float(v)
    if not math.isfinite(v):
        return "n/a" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    out = f"{v:,.{decimals}f}"
    return "0" + out[2:] if out.startswith("-0") and float(out.replace(",", "")) == 0 else out


def metres(v) -> str:
    return fixed(v, 1)


def km(v) -> str:
    return fixed(v, 2)


def seconds(v) -> str:
    return fixed(v, 1)


def minutes(v) -> str:
    return fixed(v, 1)


def percent(share) -> str:
    """A share in 0..1 as a percentage: ``0.123`` -> ``12.3%``."""
    s = fixed(None if share is None else 100.0 * float(share), 1)
    return s if s == "n/a" else s + "%"


def cost(v) -> str:
    return fixed(v, 1)


def kilojoules(v) -> str:
    return fixed(v, 1)


def km2(v) -> str:
    return fixed(v, 3)


def megabytes(v) -> str:
    return fixed(v, 1)


def count(v) -> str:
    return fixed(v, 0)


def size_px(width: int, height: int) -> str:
    """Raster size as GDAL gives it, width first: ``1182x901 px``."""
    return f"{int(width)}x{int(height)} px"


def progress_number(v, total) -> str:
    """A progress count: whole numbers grouped (``13,000/260,000``), fractions of a small total with two decimals."""
    if total is not None and float(total) >= 100 or float(v).is_integer() and (total is None or float(total).is_integer()):
        return count(v)
    return fixed(v, 2)


def route_row(name, length_m, cost_, time_s, energy_kj, share_low, share_high) -> list[str]:
    """One row under :data:`ROUTE_HEADERS`: metres, cost, minutes, kJ and two shares as percentages."""
    return [str(name), metres(length_m), cost(cost_), minutes(float(time_s) / 60.0), kilojoules(energy_kj),
            percent(share_low), percent(share_high)]


def battery_line(needed_kj, usable_kj, battery_kj, ok: bool) -> str:
    """The battery verdict under a route table (route, estimate, demo)."""
    return (f"battery: {kilojoules(needed_kj)} kJ needed of {kilojoules(usable_kj)} kJ usable "
            f"({kilojoules(battery_kj)} kJ minus reserve): {'suffices' if ok else 'DOES NOT suffice'}")

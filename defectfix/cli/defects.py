"""``defectfix defects simulate`` and ``defectfix defects classify``: ISO 13406-2 defect maps."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from .common import out

__all__ = ["register"]


class IsoClass(str, Enum):
    I = "I"
    II = "II"
    III = "III"
    IV = "IV"


def simulate(
    out_file: Path = typer.Option(..., "--out", help="Output map (.json, .csv or .png)."),
    iso_class: Optional[IsoClass] = typer.Option(
        None, "--class", help="Simulate the most defects a class allows, none in clusters but --clusters."),
    density_multiplier: Optional[float] = typer.Option(
        None, help="Multiple of the class IV densities, uniformly placed (1 = class IV's counts)."),
    width: int = typer.Option(1280, min=1, help="Panel width in pixels (the prototype's by default)."),
    height: int = typer.Option(720, min=1, help="Panel height in pixels."),
    seed: int = typer.Option(0, help="Random seed: the same options give the same map."),
    clusters: int = typer.Option(
        0, min=0, help="Clusters (pairs within a 5 x 5 window): with --class part of its defects and within "
                       "its cluster limits (class I allows none), with --density-multiplier added to them."),
):
    """Simulate a seeded ISO 13406-2 defect map."""
    from ..defects import DefectMap
    from ..errors import DefectfixError

    if (iso_class is None) == (density_multiplier is None):
        raise DefectfixError("give exactly one of --class and --density-multiplier")
    defects = DefectMap.simulate(width, height, iso_class=iso_class.value if iso_class else None,
                                 density_multiplier=density_multiplier, seed=seed, clusters=clusters)
    defects.write(out_file)
    result = defects.classify()
    out.print(f"wrote {out_file}: {result.counts}, class {result.iso_class}")


def classify(
    map_file: Path = typer.Argument(..., help="Defect map (.json, .csv or .png)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
    width: Optional[int] = typer.Option(None, help="Panel width (for CSV maps without a size)."),
    height: Optional[int] = typer.Option(None, help="Panel height (for CSV maps without a size)."),
):
    """Classify a defect map into ISO 13406-2 class I-IV and say which counts decided it."""
    from ..defects import DefectMap

    result = DefectMap.read(map_file, width=width, height=height).classify()
    if as_json:
        out.print_json(json.dumps(result.to_dict()))
        return
    out.print(f"class {result.iso_class}")
    for key, value in result.counts.items():
        out.print(f"  {key}: {value}")
    for reason in result.reasons:
        out.print(f"  {reason}")


def register(app: typer.Typer) -> None:
    """Add the ``defects`` group to ``app``."""
    group = typer.Typer(help="Simulate and classify ISO 13406-2 defect maps.", no_args_is_help=True)
    group.command("simulate")(simulate)
    group.command("classify")(classify)
    app.add_typer(group, name="defects")

"""The nesting tree of the compartment surfaces and the labels each one encloses.

:data:`SURFACE_TREE` names every compartment surface, its label and its parent surface; a
surface encloses its own label and every label below it. :func:`surface_label_sets` restricts
the tree to the labels present. The checks, the fields and the extraction all read it, so it
sits below them.
"""

from typing import Dict, Optional, Sequence, Tuple

from BrainMeshLib.core import labels as L

#: (surface name, label value, parent surface name): the nesting of the compartments.
#: A surface encloses its own label and every label below it in this tree.
SURFACE_TREE: Tuple[Tuple[str, int, Optional[str]], ...] = (
    ("scalp", L.SCALP, None),
    ("skull", L.SKULL, "scalp"),
    ("csf", L.CSF, "skull"),
    ("grey_matter", L.GREY_MATTER, "csf"),
    ("white_matter", L.WHITE_MATTER, "grey_matter"),
    ("lateral_ventricles", L.LATERAL_VENTRICLES, "white_matter"),
    ("third_ventricle", L.THIRD_VENTRICLE, "white_matter"),
    ("fourth_ventricle", L.FOURTH_VENTRICLE, "white_matter"),
)
TISSUE_LABELS = tuple(value for _, value, _ in SURFACE_TREE)
#: vessels cross compartments: their surfaces stand alone, their voxels join the tissue around
VESSEL_LABELS = (L.ARTERIES, L.VEINS)
#: surfaces that may have more than one component (two lateral ventricles, many vessels)
MULTI_COMPONENT = ("lateral_ventricles", "arteries", "veins")


def surface_label_sets(present: Sequence[int]) -> Dict[str, dict]:
    """The nesting tree restricted to the labels present.

    Parameters
    ----------
    present : label values found in the label map.

    Returns
    -------
    dict name -> {"value", "union" (tuple of label values enclosed), "parent" (name or None)},
    in top-down order (a parent before its children).
    """
    present = set(int(v) for v in present)
    by_name = {name: (value, parent) for name, value, parent in SURFACE_TREE}

    def descendants(name):
        out = []
        for child, value, parent in SURFACE_TREE:
            if parent == name:
                out.append(value)
                out.extend(descendants(child))
        return out

    tree = {}
    for name, value, parent in SURFACE_TREE:
        if value not in present:
            continue
        while parent is not None and by_name[parent][0] not in present:
            parent = by_name[parent][1]
        tree[name] = {"value": value, "union": tuple(sorted({value, *descendants(name)})),
                      "parent": parent}
    return tree

"""The label table of docs/DESIGN.md: values, names, colors and Slicer terminology codes.

One label per voxel; compartments never overlap. Colors are RGB 0-255.
Terminology entries follow Slicer's format
``<CodingScheme>^<CodeValue>^<CodeMeaning>``: the SNOMED CT codes of Slicer's General
Anatomy list (``SegmentationCategoryTypeModifier-SlicerGeneralAnatomy.json``), collected
with the two it lacks (scalp, third ventricle) in Resources/BrainMeshTerminology.json.
"""

from dataclasses import dataclass
from typing import Dict, List, Tuple


@dataclass(frozen=True)
class Label:
    value: int
    name: str
    color: Tuple[int, int, int]
    category: str          # SCT code triplet "SCT^code^meaning"
    type: str              # SCT code triplet

    @property
    def color_float(self) -> Tuple[float, float, float]:
        return tuple(c / 255.0 for c in self.color)

    @property
    def terminology(self) -> str:
        """Slicer terminology entry string (TerminologyEntry tag of .seg.nrrd)."""
        return ("Segmentation category and type - 3D Slicer General Anatomy list"
                f"~{self.category}~{self.type}~^^~Anatomic codes - DICOM master list~^^~^^")


_TISSUE = "SCT^85756007^Tissue"
_STRUCT = "SCT^123037004^Anatomical Structure"

LABELS: List[Label] = [
    Label(1, "scalp", (241, 214, 145), _STRUCT, "SCT^41695006^Scalp"),
    Label(2, "skull", (255, 255, 255), _STRUCT, "SCT^89546000^Skull"),
    Label(3, "csf", (128, 174, 255), _STRUCT, "SCT^35951006^Subarachnoid space"),
    Label(4, "grey_matter", (90, 90, 90), _STRUCT, "SCT^389081007^Gray Matter"),
    Label(5, "white_matter", (200, 200, 200), _STRUCT, "SCT^389080008^White Matter"),
    Label(6, "lateral_ventricles", (100, 150, 255), _STRUCT, "SCT^66720007^Lateral ventricle"),
    Label(7, "third_ventricle", (70, 130, 230), _STRUCT, "SCT^49841001^Third ventricle"),
    Label(8, "fourth_ventricle", (40, 100, 200), _STRUCT, "SCT^35918002^Fourth ventricle"),
    Label(9, "arteries", (220, 30, 30), _TISSUE, "SCT^51114001^Artery"),
    Label(10, "veins", (20, 40, 150), _TISSUE, "SCT^29092000^Vein"),
]

#: the spine outputs' labels (docs/DESIGN.md "Additions (2026-12-24)"): not in the head's
#: label maps, so kept apart from LABELS
SPINE_LABELS: List[Label] = [
    Label(11, "spinal_cord", (255, 244, 209), _STRUCT, "SCT^2748008^Spinal cord"),
    Label(12, "spinal_csf", (150, 190, 255), _STRUCT, "SCT^35951006^Subarachnoid space"),
]
SPINE_BY_VALUE: Dict[int, Label] = {lab.value: lab for lab in SPINE_LABELS}

BY_VALUE: Dict[int, Label] = {lab.value: lab for lab in LABELS}
BY_NAME: Dict[str, Label] = {lab.name: lab for lab in LABELS}

SCALP, SKULL, CSF, GREY_MATTER, WHITE_MATTER = 1, 2, 3, 4, 5
LATERAL_VENTRICLES, THIRD_VENTRICLE, FOURTH_VENTRICLE = 6, 7, 8
ARTERIES, VEINS = 9, 10
SPINAL_CORD, SPINAL_CSF = 11, 12

#: labels 3..8: everything inside the inner skull (intracranial volume, vessels aside)
INTRACRANIAL = (CSF, GREY_MATTER, WHITE_MATTER, LATERAL_VENTRICLES, THIRD_VENTRICLE, FOURTH_VENTRICLE)
#: all CSF compartments
ALL_CSF = (CSF, LATERAL_VENTRICLES, THIRD_VENTRICLE, FOURTH_VENTRICLE)
VENTRICLES = (LATERAL_VENTRICLES, THIRD_VENTRICLE, FOURTH_VENTRICLE)

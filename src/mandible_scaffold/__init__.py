"""mandible-scaffold: CT scan to printable porous scaffold for mandible repair.

All coordinates are millimetres in the DICOM patient frame LPS (x to the patient's
left, y to posterior, z to superior) unless a docstring says otherwise.
"""

__version__ = "0.1.0"

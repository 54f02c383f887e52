"""DICOM in and out: RT Structure Set import (``jointopt import-dicom``) and the shared helpers (value formatting,
attribute sanitizing, UIDs) that the export (:mod:`jointopt.report.dicom`) uses too. pydicom 3 is the library."""

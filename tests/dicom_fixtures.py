"""Writing a label map as a DICOM series, one slice a file (for the readers' tests)."""

from pathlib import Path

import numpy as np
import pytest


def write_dicom_slice(path, pixels, series, spacing_mm, position_mm) -> Path:
    """One axial slice of a label map (``pixels (rows, columns)``, uint16) of series ``series``:
    pixel spacing ``(between rows, between columns)`` in mm, the first pixel at
    ``position_mm`` (LPS), columns along L and rows along P."""
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, SecondaryCaptureImageStorage, generate_uid

    ds = pydicom.Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.MediaStorageSOPClassUID = SecondaryCaptureImageStorage
    ds.SOPClassUID = SecondaryCaptureImageStorage
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.SeriesInstanceUID = series
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.PixelSpacing = list(spacing_mm)
    ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    ds.ImagePositionPatient = list(position_mm)
    ds.PixelData = np.ascontiguousarray(pixels, dtype=np.uint16).tobytes()
    path = Path(path)
    ds.save_as(path, enforce_file_format=True)
    return path


def new_series_uid() -> str:
    pytest.importorskip("pydicom")
    from pydicom.uid import generate_uid

    return generate_uid()

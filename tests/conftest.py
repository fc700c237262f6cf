"""Shared test fixtures: the data folder (from FACESCAN_DATA, default ../shared/data) and the face model."""

import pytest

from facescan import settings


@pytest.fixture(scope="session")
def data_dir():
    """The data folder; fails (not skips) with the setting's name when it is absent."""
    path = settings.data_dir()
    if not (path / "ict-facekit").is_dir():
        pytest.fail(f"test data not found at {path}: set {settings.DATA_SETTING} to the folder holding ict-facekit/ "
                    "and procam-graycode/ (default ../shared/data beside the project)")
    return path


@pytest.fixture(scope="session")
def face_model(data_dir):
    from facescan.sim.face_model import FaceModel
    return FaceModel.load()

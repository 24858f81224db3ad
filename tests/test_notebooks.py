"""The notebooks run top to bottom (nbclient, one kernel each, with a timeout) and print what they promise."""

from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
TIMEOUT_S = 300  # per cell


def _run(name: str):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    text = []
    images = 0
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            text.append(out.get("text", "") or out.get("data", {}).get("text/plain", ""))
            images += "image/png" in out.get("data", {})
    return "\n".join(text), images


def test_every_notebook_is_tested():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(
        ["01_quick_start.ipynb", "02_graph_vs_svd.ipynb", "03_features_gallery.ipynb", "04_real_data.ipynb", "05_real_errors.ipynb", "06_export.ipynb"])  # 05: tests/test_noise.py, 06: tests/test_export.py


def test_quick_start():
    text, images = _run("01_quick_start.ipynb")
    assert "final position error [mm]" in text and "bodies" in text
    assert images >= 1


def test_graph_vs_svd():
    text, images = _run("02_graph_vs_svd.ipynb")
    assert "median_final_position_mm" in text and "worst_final_position_mm" in text
    assert images >= 2


def test_features_gallery():
    text, images = _run("03_features_gallery.ipynb")
    for name in ("bottle", "orange", "book", "hammer", "drill", "phone"):
        assert name in text
    assert images >= 1


def test_real_data(real_data):
    text, images = _run("04_real_data.ipynb")
    assert "hand_embodiment_recording.tsv: 6000 frames" in text
    assert "ktk_kinematics_racing_propulsion.c3d: 700 frames" in text
    # the kinematic timeline: what it finds on the one-glove recording, checked against the pillow's markers
    assert "still, carried stretches of the right hand; kept: 1" in text
    assert "pillow markers as a rigid set: does not hold together" in text
    assert "with the pillow's markers deciding: TimelineError" in text and "no grasp found from the object markers" in text
    assert images >= 2

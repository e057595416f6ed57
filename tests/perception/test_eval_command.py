"""`needle eval` on a GOT-10k folder written by someone else (not by needle synth)."""
import json

import cv2
import numpy as np

from needle.cli import main


def write_foreign_dataset(root, sequences=2, frames=12):
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (120, 200), dtype=np.uint8), (3, 3), 0)
    names = []
    for s in range(sequences):
        folder = root / f"video_{s}"
        folder.mkdir(parents=True)
        lines, absence = [], []
        for i in range(frames):
            shift = 2.0 * i
            image = cv2.warpAffine(texture, np.float32([[1, 0, shift], [0, 1, 0]]), (200, 120),
                                   borderMode=cv2.BORDER_REFLECT)
            cv2.imwrite(str(folder / f"{i + 1:08d}.jpg"), image)
            lines.append(f"{90 + shift:.2f},{55},{10},{10}")
            absence.append("1" if i in (5, 6) else "0")
        (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        if s == 0:   # one sequence with the optional files, one without
            (folder / "absence.label").write_text("\n".join(absence) + "\n")
            (folder / "meta.json").write_text(json.dumps({"mm_per_px": [0.3, 0.3], "medium": "phantom"}))
        names.append(folder.name)
    (root / "list.txt").write_text("\n".join(names) + "\n")


def test_eval_foreign_dataset_with_ncc(tmp_path, capsys):
    write_foreign_dataset(tmp_path / "data")
    code = main(["eval", "--data", str(tmp_path / "data"), "--tracker", "ncc", "--out", str(tmp_path / "out")])
    assert code == 0
    printed = capsys.readouterr().out
    assert "Table I" in printed and "Table II" in printed and "Tip-invisible" in printed
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    ncc = metrics["trackers"]["ncc"]
    assert ncc["overall"]["frames"] == 2 * 11        # init frames not scored
    assert ncc["overall"]["precision"] > 0.9          # a translating texture is easy for NCC
    assert ncc["invisible"]["frames"] == 2
    assert set(ncc["per_medium"]) == {"phantom", "all"}
    assert ncc["overall"]["tip_error_mm_mean"] is not None  # from the sequence that has mm_per_px
    for name in ("success.png", "precision.png", "tables.txt"):
        assert (tmp_path / "out" / name).stat().st_size > 0


def test_eval_refuses_existing_results(tmp_path, capsys):
    write_foreign_dataset(tmp_path / "data", sequences=1, frames=3)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "metrics.json").write_text("{}")
    assert main(["eval", "--data", str(tmp_path / "data"), "--tracker", "ncc", "--out", str(tmp_path / "out")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "out" / "metrics.json").read_text() == "{}"

"""sequencer/assets.py: a cached policy is found by its provenance. Computed
here for real on a demonstration set laid out as `collect` leaves it
(demos/<workpiece>-single/episodes.json and one recording per episode), so
a broken import or key in ``Assets.provenance`` fails here, not in the
first experiment that trains (it once did: shared/provenance's sha256_file)."""
from __future__ import annotations

import hashlib
import json

from decompgrind.services.sequencer.assets import WP_T, Assets
from decompgrind.shared import settings as settings_mod


def lay_out_demonstrations(root, episodes_per_workpiece: int = 2) -> list:
    files = []
    for wp in WP_T:
        d = root / "demos" / f"{wp}-single"
        d.mkdir(parents=True)
        ids = [f"{wp}.demonstrate.s{i}" for i in range(episodes_per_workpiece)]
        (d / "episodes.json").write_text(json.dumps([{"id": i, "workpiece": wp} for i in ids]))
        for i in ids:
            f = d / f"cell0-{i}.mcap"
            f.write_bytes(f"recording of {i}".encode())
            files.append(f)
    return files


def test_provenance_names_the_set_recipe_settings_and_each_recording_by_content(tmp_path):
    files = lay_out_demonstrations(tmp_path)
    assets = Assets(tmp_path, train_args=["--epochs", "3"])
    prov = assets.provenance("wp-t")
    assert prov["set"] == "wp-t" and prov["recipe"] == ["--epochs", "3", "--inits", "3"]    # the set's own part last
    lc = settings_mod.load("lcfa", None, [])["lcfa"]
    assert prov["settings"] == {k: lc[k] for k in ("hidden", "layers", "window", "decimation", "train")}
    assert prov["recordings"] == sorted(hashlib.sha256(f.read_bytes()).hexdigest() for f in files)
    json.dumps(prov)                                   # it is what the .json beside the policy stores
    path = assets.model_path("wp-t")
    assert path.parent == tmp_path and path.name.startswith("lcfa-wp-t-") and path.suffix == ".pt"
    # the same inputs give the same file; another recipe or another demonstration's content does not
    assert Assets(tmp_path, train_args=["--epochs", "3"]).model_path("wp-t") == path
    assert Assets(tmp_path, train_args=["--epochs", "4"]).model_path("wp-t") != path
    files[0].write_bytes(b"another demonstration")
    assert assets.model_path("wp-t") != path

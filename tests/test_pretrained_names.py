"""The shipped networks by name (`pretrained.NAMED`): what each name loads, and that a path is
never mistaken for a name."""

import json
from pathlib import Path

import numpy as np
import pytest

from ndfjax import checkpoint, pretrained


def test_names_resolve_to_shipped_folders():
    assert pretrained.resolve(None) == pretrained.DEFAULT_DIR
    assert pretrained.resolve("") == pretrained.DEFAULT_DIR
    assert pretrained.resolve("shipped") == pretrained.resolve("v1") == pretrained.DEFAULT_DIR
    assert pretrained.resolve("rich") == pretrained.WEIGHTS_ROOT / "occnet_rich"
    # A path spelled differently from a name stays a path, even if the folder does not exist.
    assert pretrained.resolve("./rich") == Path("./rich")
    assert pretrained.resolve(Path("rich")) == Path("rich")  # Path objects are never names


@pytest.mark.parametrize("name,family", [("shipped", "v1"), ("rich", "rich")])
def test_each_name_loads_a_network_of_its_family(name, family):
    ident = pretrained.weights_identity(name)
    assert ident["family"] == family
    assert Path(ident["folder"]) == pretrained.resolve(name).resolve()
    meta = json.loads((pretrained.resolve(name) / "config.json").read_text())
    assert meta["train"].get("family", "v1") == family
    net_cfg, params = pretrained.load_pretrained(name)  # verifies every checksum
    n = sum(a.size for a in checkpoint.flatten_tree(params).values())
    assert n == ident["n_params"]


def test_the_two_networks_differ_with_one_architecture():
    cfg_a, a = pretrained.load_pretrained("shipped")
    cfg_b, b = pretrained.load_pretrained("rich")
    assert cfg_a == cfg_b  # the reference-size network both
    fa, fb = checkpoint.flatten_tree(a), checkpoint.flatten_tree(b)
    assert fa.keys() == fb.keys()
    assert any(not np.array_equal(np.asarray(fa[k]), np.asarray(fb[k])) for k in fa)


def test_unknown_folder_names_the_choices(tmp_path):
    with pytest.raises(FileNotFoundError, match="names: .*rich.*shipped"):
        pretrained.load_pretrained(str(tmp_path / "nowhere"))

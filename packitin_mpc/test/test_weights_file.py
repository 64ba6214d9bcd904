"""A bad weights file is one clear ValueError naming the file and what is wrong, never a
traceback from the YAML parser or a NaN that passes."""

import pytest

from packitin_mpc.costs import DEFAULT_WEIGHTS, load_weights


def written(tmp_path, text: str):
    path = tmp_path / "weights.yaml"
    path.write_text(text)
    return path


def packaged_with(old: str, new: str) -> str:
    text = DEFAULT_WEIGHTS.read_text()
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("text, says", [
    ("stages: [PRE_PACK: {pos_x: {w: 1}}\n", "not valid YAML: while parsing"),
    ("- just\n- a list\n", "must be a mapping"),
    (packaged_with("  ee_force: 10.0\n", "  ee_force: .nan\n"), "scales must be positive"),
    (packaged_with("  ee_force: 10.0\n", "  ee_force: ten\n"), "scales must map"),
    (packaged_with("or_decay_steps: 800", "or_decay_steps: 0.5"), "or_decay_steps"),
    (packaged_with("    pos_x: {w: 2.0, w_f: 100.0}", "    pos_x: 5"), "pos_x needs w and w_f"),
    (packaged_with("    pos_x: {w: 2.0, w_f: 100.0}", "    pos_x: {w: .nan, w_f: 100.0}"),
     "non-negative numbers"),
    (packaged_with("  ee_force: 0.0\nstages:", "  ee_force: true\nstages:"),
     "insert_retry_factors.ee_force"),
])
def test_a_bad_weights_file_is_refused_with_what_is_wrong(tmp_path, text, says):
    path = written(tmp_path, text)
    with pytest.raises(ValueError, match=str(path)) as error:
        load_weights(path)
    assert says in str(error.value) and "\n" not in str(error.value)


def test_a_missing_file_is_refused_and_the_packaged_one_loads(tmp_path):
    with pytest.raises(ValueError, match="cannot be read"):
        load_weights(tmp_path / "missing.yaml")
    assert load_weights().scales["ee_force"] == 10.0

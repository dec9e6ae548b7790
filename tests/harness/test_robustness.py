"""Seeded fuzz of the public entry points: every case either works or fails with a one-line error
(ValueError / FileNotFoundError) that names the file or the argument at fault; no other exception,
no hang, nothing written outside the output folder.

Cases: clouds with NaN / inf / empty / huge / duplicate / too few points through rgm-register's
pipeline; mutated gt.log and gt.info files through load_benchmark; mutated pkl pair lists; cut and
flipped npz caches and checkpoints; mutated fragment files.
"""
import pickle
import shutil

import numpy as np
import pytest

from rgm_scene.checkpoint import load_checkpoint, load_model
from rgm_scene.data.threedmatch import load_benchmark, load_fragment, load_pair_list
from rgm_scene.pipeline import PairOutput, register
from rgm_scene.register import register_files

SPLIT = "Synth3DMatch"
ALLOWED = (ValueError, FileNotFoundError, RuntimeError)  # RuntimeError: "registration failed"
COUNT = {"cases": 0, "worked": 0}


@pytest.fixture(scope="module")
def setup(tiny_setup):
    root, ckpt, _ = tiny_setup
    yield root, ckpt
    print(f"\nfuzz: {COUNT['cases']} cases, {COUNT['worked']} worked, the rest failed in one line")


def _case(fn, *names):
    """Run one case: it works, or raises an allowed error whose one-line message holds a name."""
    COUNT["cases"] += 1
    try:
        fn()
    except ALLOWED as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, repr(msg)
        assert any(n in msg for n in names), (names, msg)
        return False
    COUNT["worked"] += 1
    return True


def _mutate_text(text: str, rng) -> str:
    lines = text.splitlines()
    k = int(rng.integers(len(lines)))
    op = rng.integers(7)
    if op == 0:
        del lines[k]
    elif op == 1:
        lines[k] = lines[k] + " 7"
    elif op == 2:
        words = lines[k].split()
        words[int(rng.integers(len(words)))] = rng.choice(["nan", "inf", "x", "1e999", "-", "0x1"])
        lines[k] = " ".join(words)
    elif op == 3:
        return text[: int(rng.integers(len(text)))]
    elif op == 4:
        lines.insert(k, "")
    elif op == 5:
        lines[k] = "\x00\xff" + lines[k]
    else:
        lines[k] = lines[k].replace(" ", "\t")
    return "\n".join(lines) + "\n"


def test_fuzz_metadata(setup, tmp_path):
    root, _ = setup
    rng = np.random.default_rng(0)
    scene = sorted((root / SPLIT).iterdir())[0].name
    for t in range(150):
        case = tmp_path / f"m{t}"
        shutil.copytree(root / SPLIT / scene, case / SPLIT / scene)
        name = ("gt.log", "gt.info")[t % 2]
        f = case / SPLIT / scene / name
        f.write_bytes(_mutate_text(f.read_text(), rng).encode("utf-8", "surrogateescape"))
        _case(lambda: load_benchmark(case, SPLIT), str(f))
    for t in range(40):
        good = root / "train.pkl"
        data = good.read_bytes()
        bad = tmp_path / f"p{t}.pkl"
        cut = bytearray(data[: int(rng.integers(1, len(data)))] if t % 2 else data)
        if t % 2 == 0:
            for _ in range(3):
                cut[int(rng.integers(len(cut)))] = int(rng.integers(256))
        bad.write_bytes(bytes(cut))
        _case(lambda: load_pair_list(bad), str(bad))
    odd = tmp_path / "odd.pkl"
    odd.write_bytes(pickle.dumps({"src": ["a/cloud_bin_1.ply"], "tgt": ["a/cloud_bin_0.ply"], "rot": [np.eye(2)],
                                  "trans": [np.zeros(3)]}))
    _case(lambda: load_pair_list(odd), str(odd))


def test_fuzz_clouds(setup, tmp_path):
    root, ckpt = setup
    model, cfg, dev, _ = load_model(ckpt, "cpu")
    rng = np.random.default_rng(1)
    tgt = load_fragment(root / "synth-test-000" / "cloud_bin_0.npy")
    good = load_fragment(root / "synth-test-000" / "cloud_bin_1.npy")
    variants = {
        "nan": lambda x: np.where(rng.random(x.shape) < 0.01, np.nan, x),
        "inf": lambda x: np.where(rng.random(x.shape) < 0.01, np.inf, x),
        "empty": lambda x: x[:0],
        "huge": lambda x: x * 1e7,
        "far": lambda x: x + 1e8,
        "duplicates": lambda x: np.repeat(x[:1], 5000, axis=0),
        "few": lambda x: x[:50],
        "flat": lambda x: x * np.array([1.0, 1.0, 0.0]),
        "ints": lambda x: (x * 100).astype(np.int64),
        "shape": lambda x: x[:, :2],
    }
    for name, fn in variants.items():
        bad = fn(good.astype(np.float64))
        if name in ("nan", "empty", "huge", "shape"):
            _case(lambda: register(model, tgt, bad, cfg, dev), "tgt")
        path = tmp_path / f"{name}.npy"
        np.save(path, bad)
        _case(lambda: load_fragment(path), str(path))
    # through the command's function: nothing is written outside --out
    before = sorted(p.name for p in tmp_path.iterdir())
    for name in variants:
        out = tmp_path / f"out_{name}"
        worked = _case(lambda: register_files(tmp_path / f"{name}.npy", root / "synth-test-000" / "cloud_bin_0.npy",
                                              ckpt, out, "cpu"), f"{name}.npy", "src", "registration failed")
        assert worked or not out.exists()
    after = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("out_"))
    assert after == before
    for k in range(10):
        blob = tmp_path / f"blob{k}.ply"
        blob.write_bytes(rng.integers(0, 256, int(rng.integers(0, 2000)), dtype=np.uint8).tobytes())
        _case(lambda: load_fragment(blob), str(blob))


def test_fuzz_cache_and_checkpoint_files(setup, tmp_path):
    root, ckpt = setup
    rng = np.random.default_rng(2)
    pair = PairOutput(C=rng.random((20, 25)).astype(np.float32), src_nodes=rng.random((20, 3)).astype(np.float32),
                      tgt_nodes=rng.random((25, 3)).astype(np.float32))
    good = tmp_path / "good.npz"
    pair.to_npz(good, {"t_data": 0.0})
    loaded, _ = PairOutput.from_npz(good)
    assert np.array_equal(loaded.C, pair.C) and np.array_equal(loaded.src_nodes, pair.src_nodes)
    for name, src in (("cache", good), ("ckpt", ckpt)):
        data = src.read_bytes()
        for t in range(25):
            bad = tmp_path / f"{name}{t}{src.suffix}"
            if t % 2:
                bad.write_bytes(data[: int(rng.integers(0, len(data)))])
            else:
                b = bytearray(data)
                for _ in range(4):
                    b[int(rng.integers(len(b)))] ^= 0xFF
                bad.write_bytes(bytes(b))
            if name == "cache":
                _case(lambda: PairOutput.from_npz(bad), str(bad))
            else:
                _case(lambda: load_checkpoint(bad), str(bad))
    assert COUNT["cases"] >= 200

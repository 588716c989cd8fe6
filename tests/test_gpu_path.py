"""VLOC_DEVICE for every torch network (descriptor, XFeat, LighterGlue) and FAISS, without a GPU:
the CPU path runs on the CPU, and a GPU asked for but missing is refused (torch) or reported
(FAISS, whose search is exact on either) with the reason, never silently replaced."""

from __future__ import annotations

import logging

import faiss
import numpy as np
import pytest
import torch

from services.common.images import read_image_file
from services.descriptor.runtime import torch_device
from services.index import store
from services.rerank import get_preset
from services.rerank.features import XFeatExtractor
from services.rerank.matching import LighterGlueMatcher

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="the refusals need a machine without CUDA")


@no_gpu
@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_torch_device_refuses_a_gpu_it_cannot_see(device):
    with pytest.raises(RuntimeError, match=f"VLOC_DEVICE={device}, but this torch .* sees no CUDA device"):
        torch_device(device)
    assert torch_device("cpu") == torch.device("cpu")


@no_gpu
def test_xfeat_and_lighterglue_read_vloc_device_and_refuse_a_missing_gpu(monkeypatch):
    config = get_preset("xfeat-lighterglue")
    monkeypatch.setenv("VLOC_DEVICE", "cuda")
    with pytest.raises(RuntimeError, match="no CUDA device"):
        XFeatExtractor(config)
    with pytest.raises(RuntimeError, match="no CUDA device"):
        LighterGlueMatcher(config)


@pytest.mark.slow
def test_xfeat_and_lighterglue_on_the_cpu_match_a_real_pair(monkeypatch, shared_data):
    monkeypatch.setenv("VLOC_DEVICE", "cpu")
    config = get_preset("xfeat-lighterglue")
    extract, match = XFeatExtractor(config), LighterGlueMatcher(config)
    # the wheel's XFeat puts itself on CUDA whenever torch sees one; VLOC_DEVICE=cpu must win
    assert all(p.device.type == "cpu" for p in extract._model.parameters())
    assert all(p.device.type == "cpu" for p in match._model.parameters())
    first, second = (
        extract(read_image_file(shared_data / "pairs" / name)) for name in ("DSC_0410.JPG", "DSC_0411.JPG")
    )
    # docs/rerank.md: 712 matches on this pair; far fewer means the devices' tensors got mixed up
    assert len(match(first, second)) > 400


def test_faiss_without_a_gpu_keeps_the_index_on_the_cpu_and_says_so(caplog):
    index = faiss.IndexFlatIP(8)
    index.add(np.eye(8, dtype=np.float32))
    if faiss.get_num_gpus() > 0:
        pytest.skip("this FAISS sees a GPU")
    with caplog.at_level(logging.WARNING, logger="vloc.index"):
        assert store.on_device(index, "cuda") is index
    assert "sees no GPU: the index stays on the CPU" in caplog.text
    assert store.on_device(index, "cpu") is index


def test_faiss_refuses_a_gpu_number_the_machine_does_not_have(monkeypatch):
    # a GPU build that sees one GPU, asked for the second: refused before any copy is tried
    monkeypatch.setattr(faiss, "StandardGpuResources", object, raising=False)
    monkeypatch.setattr(faiss, "get_num_gpus", lambda: 1)
    with pytest.raises(ValueError, match=r"VLOC_DEVICE=cuda:1, but FAISS sees 1 GPU\(s\)"):
        store.on_device(faiss.IndexFlatIP(8), "cuda:1")

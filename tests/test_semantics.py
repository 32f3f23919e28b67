"""Per-class recall of reconstructions: does the VQ-VAE keep the vehicles a policy must brake for?"""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from semi_torchrl.envs.bev import CLASS_NAMES, EGO, PALETTE, ROAD, ROUTE, VEHICLE
from semi_torchrl.modules.semantics import (
    boundary_recall,
    class_confusion,
    class_recall,
    palette_classes,
)
from semi_torchrl.trainers import train_vqvae


def _image(classes: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(PALETTE[classes].transpose(2, 0, 1).copy())  # uint8 [3, H, W]


def test_palette_classes_round_trip_and_nearest_colour():
    cls = np.random.default_rng(0).integers(0, len(CLASS_NAMES), (8, 8))
    img = _image(cls)
    assert torch.equal(palette_classes(img), torch.as_tensor(cls))
    noisy = (img.float() / 255 + 0.05).clamp(0, 1)  # a decoder's float output, slightly off
    assert torch.equal(palette_classes(noisy), torch.as_tensor(cls))


def test_recall_sees_a_reconstruction_that_erases_vehicles():
    cls = np.full((16, 16), ROAD)
    cls[4:6, 4:5] = VEHICLE  # a few pixels, as on a real BEV
    cls[10:12, 8:9] = EGO
    target = _image(cls)
    erased = cls.copy()
    erased[cls == VEHICLE] = ROAD
    r = class_recall(target, _image(erased).float() / 255)
    assert r["vehicle"] == 0.0 and r["road"] == 1.0 and r["ego"] == 1.0
    assert "route" not in r  # absent classes are not scored
    mse = float(((target.float() - _image(erased).float()) / 255).pow(2).mean())
    assert mse < 0.01  # what a plain MSE sees


def test_confusion_and_boundary_recall_say_where_a_thin_class_is_lost():
    cls = np.full((12, 12), ROAD)
    cls[:, 4:7] = ROUTE  # a 3-px route: columns 4 and 6 are its boundary, 5 its inside
    cls[2:4, 7:9] = VEHICLE  # a vehicle beside it
    target = _image(cls)[None]
    out = cls.copy()
    out[2:4, 6] = VEHICLE  # the vehicle bleeds one pixel into the route's edge (2 pixels)
    out[8, 5] = ROAD  # one inner route pixel lost to road
    recon = _image(out)[None].float() / 255
    conf = class_confusion(target, recon)
    r, v, road = CLASS_NAMES.index("route"), CLASS_NAMES.index("vehicle"), CLASS_NAMES.index("road")
    assert conf[r, r] == 33 and conf[r, v] == 2 and conf[r, road] == 1 and int(conf.sum()) == 144
    assert float(conf[r, r] / conf[r].sum()) == pytest.approx(class_recall(target, recon)["route"])
    b = boundary_recall(target, recon, "route")
    assert b["pixels"] == 36 and b["boundary_share"] == pytest.approx(24 / 36)
    assert b["recall_boundary"] == pytest.approx(22 / 24) and b["recall_inner"] == pytest.approx(11 / 12)
    assert b["missed_on_boundary"] == pytest.approx(2 / 3)
    assert b["missed_boundary_next_to"]["vehicle"] == 1.0 and b["missed_boundary_next_to"]["ego"] == 0.0


def test_train_vqvae_writes_per_class_recall_next_to_the_checkpoint(tmp_path):
    cls = np.full((32, 32), ROAD)
    cls[8:12, 8:10] = VEHICLE
    cls[20:24, 14:16] = EGO
    px = _image(cls).expand(24, 3, 32, 32).clone()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(24))
    rb.extend(TensorDict({"pixels": px}, batch_size=[24]))
    val = TensorDictReplayBuffer(storage=LazyTensorStorage(8))
    val.extend(TensorDict({"pixels": px[:8]}, batch_size=[8]))
    vq = dict(hidden_channels=8, num_res_blocks=1, num_codes=8, embedding_dim=4)
    train_vqvae(rb, dict(steps=2, batch_size=4, val_every=2, vqvae=vq), tmp_path / "vq", val_buffer=val)
    m = json.loads((tmp_path / "vq" / "metrics.json").read_text())
    assert m["step"] == 2 and set(m["recall"]) == {"road", "vehicle", "ego"}
    assert all(0.0 <= v <= 1.0 for v in m["recall"].values())
    assert set(m["precision"]) <= set(m["recall"]) and "semantics" in m and "class_weights" in m


def _scenes(n: int, seed: int) -> torch.Tensor:
    """Road frames with one 2×4-pixel car at a random place: 0.8 % of the pixels."""
    g = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        cls = np.full((32, 32), ROAD)
        y, x = g.integers(0, 28), g.integers(0, 30)
        cls[y : y + 4, x : x + 2] = VEHICLE
        out.append(_image(cls))
    return torch.stack(out)


@pytest.mark.parametrize("recon_loss", ["palette_ce", pytest.param("mse", marks=pytest.mark.slow)])
def test_the_default_objective_keeps_small_vehicles_that_mse_erases(tmp_path, recon_loss):
    """The MSE objective lets a 0.8 % class vanish (at full size: vehicle pixel recall 0.01)."""
    def buf(px):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(px.shape[0]))
        rb.extend(TensorDict({"pixels": px}, batch_size=[px.shape[0]]))
        return rb

    vq = dict(hidden_channels=16, num_res_blocks=1, num_codes=16, embedding_dim=4, recon_loss=recon_loss)
    train_vqvae(buf(_scenes(64, 0)), dict(steps=300, batch_size=16, val_every=300, lr=3e-3, vqvae=vq),
                tmp_path / recon_loss, val_buffer=buf(_scenes(16, 1)), logger="none", progress=False)
    recall = json.loads((tmp_path / recon_loss / "metrics.json").read_text())["recall"]["vehicle"]
    if recon_loss == "palette_ce":
        assert recall > 0.9  # measured 0.98
    else:
        assert recall < 0.1  # measured 0.0


def test_code_semantics_measures_specificity_and_how_often_a_mask_hides_a_vehicle():
    from semi_torchrl.modules.semantics import code_semantics

    road, veh = PALETTE[CLASS_NAMES.index("road")], PALETTE[CLASS_NAMES.index("vehicle")]
    px = torch.as_tensor(road, dtype=torch.uint8).view(3, 1, 1).repeat(200, 1, 16, 16)
    px[:, :, 4:8, 0:8] = torch.as_tensor(veh, dtype=torch.uint8).view(3, 1, 1)  # a 2-cell car
    codes = torch.zeros(200, 4, 4, dtype=torch.long)
    codes[:, 1, 0:2] = 3  # both of its cells carry the vehicle code
    s = code_semantics(codes, px, 8, mask_prob=0.6, draws=16, generator=torch.Generator().manual_seed(0))
    assert s["specificity"] == 1.0 and s["objects"] == 200 and s["codes_specific"] == 1
    assert abs(s["removal_semantic"] - 0.6) < 0.03  # one code: hidden with probability p
    assert abs(s["removal_dropout"] - 0.84) < 0.03  # two cells, half suffices: 1 - 0.4²
    assert abs(s["removal_semantic_all"] - 0.6) < 0.03  # its one code hides all of it
    codes[:, 1, 1] = 0  # half the car now wears the road's code
    s = code_semantics(codes, px, 8, mask_prob=0.6, draws=16, generator=torch.Generator().manual_seed(0))
    assert s["specificity"] == 0.5
    assert abs(s["removal_semantic_all"] - 0.36) < 0.03  # both codes must go: 0.6²

"""Schedule, data order, and the pickle-free optimizer/RNG state round trip."""

import json
import math
import random

import numpy as np
import pytest
import torch

from mobilevla.train.loop_utils import (
    EpochBatches,
    RunLogger,
    build_optimizer,
    build_scheduler,
    capture_rng,
    flatten_optimizer_state,
    iterate_forever,
    lr_lambda,
    read_log,
    restore_rng,
    unflatten_optimizer_state,
)


def test_warmup_then_cosine():
    # 100 steps, 3% warmup -> 3 warmup steps: multipliers 1/3, 2/3, 1, then cosine to 0
    assert [lr_lambda(s, 100, 3) for s in range(3)] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert lr_lambda(3, 100, 3) == pytest.approx(1.0)
    mid = 3 + (100 - 3) / 2
    assert lr_lambda(int(mid), 100, 3) == pytest.approx(0.5 * (1 + math.cos(math.pi * (int(mid) - 3) / 97)))
    assert lr_lambda(100, 100, 3) == pytest.approx(0.0, abs=1e-12)
    assert lr_lambda(50, 100, 0, "constant") == 1.0
    with pytest.raises(ValueError):
        lr_lambda(5, 10, 0, "step")
    model = torch.nn.Linear(2, 2)
    opt = build_optimizer(model.named_parameters(), lr=2e-4, weight_decay=0.01)
    sched = build_scheduler(opt, total_steps=100, warmup_ratio=0.03)
    assert opt.param_groups[0]["lr"] == pytest.approx(2e-4 / 3)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.01, 0.0]  # weight; bias undecayed
    json.dumps(sched.state_dict())  # JSON-serialisable, no pickle needed


def test_epoch_batches_are_deterministic_and_resumable():
    eb = EpochBatches(10, 3, seed=7)
    e0, e1 = eb.epoch(0), eb.epoch(1)
    assert e0 == EpochBatches(10, 3, seed=7).epoch(0) and e0 != e1
    assert sorted(i for b in e0 for i in b) == list(range(10)) and [len(b) for b in e0] == [3, 3, 3, 1]
    stream = list(zip(range(6), iterate_forever(eb.epoch, 0, 0)))
    resumed = list(zip(range(3), iterate_forever(eb.epoch, 0, 3)))
    assert [x for _, x in stream[3:]] == [x for _, x in resumed]
    r0, r1 = EpochBatches(10, 3, 7, rank=0, world=2).epoch(0), EpochBatches(10, 3, 7, rank=1, world=2).epoch(0)
    assert r0 == e0[0:4:2] and r1 == e0[1:4:2]
    with pytest.raises(ValueError, match="empty"):
        EpochBatches(0, 3, 0)


def test_optimizer_state_round_trip_continues_identically():
    torch.manual_seed(0)
    a = torch.nn.Sequential(torch.nn.Linear(4, 4), torch.nn.Linear(4, 1))
    b = torch.nn.Sequential(torch.nn.Linear(4, 4), torch.nn.Linear(4, 1))
    b.load_state_dict(a.state_dict())
    oa = build_optimizer(a.named_parameters(), 1e-2, 0.01)
    x = torch.randn(8, 4)
    for _ in range(3):
        oa.zero_grad()
        a(x).pow(2).mean().backward()
        oa.step()
    b.load_state_dict(a.state_dict())
    tensors, meta = flatten_optimizer_state(oa.state_dict())
    json.dumps(meta)
    assert all(torch.is_tensor(t) for t in tensors.values())
    ob = build_optimizer(b.named_parameters(), 1e-2, 0.01)
    ob.load_state_dict(unflatten_optimizer_state(tensors, json.loads(json.dumps(meta))))
    for m, o in ((a, oa), (b, ob)):
        o.zero_grad()
        m(x).pow(2).mean().backward()
        o.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)


def test_rng_round_trip():
    g = torch.Generator().manual_seed(3)
    tensors, meta = capture_rng({"sample": g})
    first = (random.random(), np.random.rand(), torch.rand(1).item(), torch.rand(1, generator=g).item())
    restore_rng(tensors, json.loads(json.dumps(meta)), {"sample": g})
    again = (random.random(), np.random.rand(), torch.rand(1).item(), torch.rand(1, generator=g).item())
    assert first == again


def test_run_logger_writes_jsonl_and_tensorboard(tmp_path):
    log = RunLogger(tmp_path)
    log.log(1, {"loss": 2.5, "note": "x"})
    log.log(2, {"loss": float("nan")})
    log.close()
    rows = read_log(tmp_path / "log.jsonl")
    assert [r["step"] for r in rows] == [1, 2] and rows[0]["loss"] == 2.5
    assert any((tmp_path / "tb").iterdir())


def test_run_logger_from_a_resumed_step_drops_the_redone_rows(tmp_path):
    log = RunLogger(tmp_path, tensorboard=False)
    for step in range(1, 6):
        log.log(step, {"loss": float(step)})
    log.close()
    with open(tmp_path / "log.jsonl", "a") as fh:
        fh.write('{"step": 6, "lo')  # a torn last line
    resumed = RunLogger(tmp_path, tensorboard=False, start_step=3)
    for step in (4, 5, 6):
        resumed.log(step, {"loss": step + 0.5})
    resumed.close()
    rows = read_log(tmp_path / "log.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6] and [r["loss"] for r in rows[3:]] == [4.5, 5.5, 6.5]
    RunLogger(tmp_path, tensorboard=False, start_step=0).close()  # a fresh run in the same folder starts over
    assert read_log(tmp_path / "log.jsonl") == []

"""Inference through the bindings: parity with the official outputs, input layouts, threads."""

import os
import platform
import threading

import numpy as np
import pytest

import cstr_rs
from conftest import WEIGHTS, assert_matches_reference, assert_same


def test_matches_official_outputs(baseline, reference):
    assert baseline.disparity.dtype == np.float32 and baseline.occlusion.dtype == np.float32
    assert (baseline.height, baseline.width) == (136, 212)
    assert_matches_reference(baseline, reference)


@pytest.mark.parametrize("backend", ["native", "flex", "ndarray"])
def test_each_engine_matches_official_outputs(pair, reference, backend):
    model = cstr_rs.Model(str(WEIGHTS), backend=backend)
    assert model.backend == backend
    pred = model.predict(*pair)
    # Reported by the code path that ran: flex and ndarray run the burn engine.
    assert pred.engine == backend
    assert_matches_reference(pred, reference)


@pytest.mark.parametrize("isa", cstr_rs.isa_levels())
def test_each_isa_level_this_cpu_has_matches_official_outputs(pair, reference, isa):
    model = cstr_rs.Model(str(WEIGHTS), isa=isa)
    assert model.isa == isa
    assert_matches_reference(model.predict(*pair), reference)


def test_isa_levels_start_with_portable():
    levels = cstr_rs.isa_levels()
    assert levels[0] == "portable"
    # Lowest first, on this architecture's ladder.
    if platform.machine().lower() in ("aarch64", "arm64"):
        ladder = ("portable", "neon")
    else:
        ladder = ("portable", "avx2", "avx512", "amx")
    assert levels == [level for level in ladder if level in levels]


def test_burn_and_native_engines_compute_differently(pair):
    # Same result within the parity bar, but not bit for bit: different kernels ran.
    native = cstr_rs.Model(str(WEIGHTS), backend="native").predict(*pair)
    flex = cstr_rs.Model(str(WEIGHTS), backend="flex").predict(*pair)
    assert not np.array_equal(native.disparity, flex.disparity)


def test_bf16_precision_is_close_to_official_outputs_or_refused(pair, reference):
    try:
        model = cstr_rs.Model(str(WEIGHTS), precision="bf16")
    except ValueError as err:
        assert "a CPU with a bf16 dot product: AVX512-BF16" in str(err)
        pytest.skip("this CPU has no bf16 dot product (AVX512-BF16, AMX-BF16 or FEAT_BF16)")
    assert model.precision == "bf16"
    pred = model.predict(*pair)
    # Not the parity bar (bf16 rounds the projections' inputs): close, and not equal.
    deviation = np.abs(pred.disparity - reference["disp_pred_f64"]).mean()
    assert 0 < deviation < 3.0
    assert np.abs(pred.occlusion - reference["occ_pred_f64"]).mean() < 3e-3


def test_float_input_matches_official_outputs(model, pair, reference):
    left, right = (image.astype(np.float32) / 255 for image in pair)
    assert_matches_reference(model.predict(left, right), reference)


def test_non_contiguous_and_read_only_inputs(model, pair, baseline):
    left, right = pair
    wide = np.zeros((136, 2 * 212, 3), np.uint8)
    wide[:, ::2] = left
    strided = wide[:, ::2]  # every other column: not contiguous
    fortran = np.asfortranarray(right)
    fortran.flags.writeable = False
    assert not strided.flags.c_contiguous and not fortran.flags.c_contiguous
    assert not pair[0].flags.writeable  # the fixture itself is read-only
    assert_same(model.predict(strided, fortran), baseline)


def test_reversed_strides(model, pair, baseline):
    left, right = (np.ascontiguousarray(image[::-1, ::-1])[::-1, ::-1] for image in pair)
    assert left.strides[0] < 0 and left.strides[1] < 0
    assert_same(model.predict(left, right), baseline)


@pytest.mark.parametrize("scale", [None, 255], ids=["uint8", "float32"])
def test_grayscale_is_replicated_to_rgb(model, pair, scale):
    gray = [image[:, :, 1] if scale is None else image[:, :, 1].astype(np.float32) / scale for image in pair]
    as_rgb = model.predict(*(np.repeat(g[:, :, None], 3, axis=2) for g in gray))
    assert_same(model.predict(*gray), as_rgb)
    assert_same(model.predict(*(g[:, :, None] for g in gray)), as_rgb)


def test_two_threads_predict_at_once(model, pair, baseline):
    results, start = [None, None], threading.Barrier(2)

    def work(i):
        start.wait()
        results[i] = model.predict(*pair)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert_same(results[0], results[1])
    assert_same(results[0], baseline)


def test_predict_releases_the_gil(model, pair):
    ticks, done = [0], threading.Event()

    def count():
        while not done.is_set():
            ticks[0] += 1

    counter = threading.Thread(target=count)
    counter.start()
    try:
        before = ticks[0]
        model.predict(*pair)
        during = ticks[0] - before
    finally:
        done.set()
        counter.join()
    # With the GIL held for the whole forward pass the counter would barely move.
    assert during > 10_000


def test_predict_batch_equals_single_predictions(model, pair, baseline):
    left, right = pair
    small = (left[:130, :150], right[:130, :150])
    first, second = model.predict_batch([pair, small])
    assert_same(first, baseline)
    assert second.disparity.shape == (130, 150) and second.disparity_low_res.shape == (33, 38)
    assert_same(second, model.predict(*small))
    assert model.predict_batch([]) == []


def _distinct_pairs(pair):
    """Four pairs that each give other outputs: the fixture, swapped, mirrored, and cropped."""
    left, right = pair
    return [
        pair,
        (right, left),
        (np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1])),
        (left[:120, :180], right[:120, :180]),
    ]


@pytest.mark.parametrize("jobs", [2, 3, None])
def test_predict_batch_with_jobs_gives_the_same_bits(model, pair, jobs):
    pairs = _distinct_pairs(pair)
    one_at_a_time = model.predict_batch(pairs, jobs=1)
    in_flight = model.predict_batch(pairs, jobs=jobs)
    assert len(in_flight) == len(pairs)
    for alone, together in zip(one_at_a_time, in_flight):
        assert_same(alone, together)  # bit for bit, in the order of the pairs
    assert not np.array_equal(one_at_a_time[0].disparity, one_at_a_time[1].disparity), "the pairs differ"


def test_predict_batch_jobs_must_be_positive(model, pair):
    with pytest.raises(ValueError, match="jobs must be at least 1"):
        model.predict_batch([pair], jobs=0)
    with pytest.raises(ValueError, match="pair 1"):
        model.predict_batch([pair, (pair[0], pair[1][:, :100])], jobs=2)


def test_default_plan_splits_a_machine_by_the_scaling_curve():
    assert cstr_rs.default_plan(2) == (1, 2)
    assert cstr_rs.default_plan(64) == (2, 32)
    assert cstr_rs.default_plan(128) == (4, 32)
    # One KITTI pair's peak estimate (about 270 MiB) fits in 300 MiB, two do not.
    assert cstr_rs.default_plan(64, memory_limit=300 << 20) == (1, 64)
    assert 1 <= cstr_rs.physical_cores() <= os.cpu_count()
    jobs, threads = cstr_rs.default_plan()
    assert jobs * threads <= cstr_rs.physical_cores()


def test_image_below_minimum_size_is_padded_and_cropped(model, pair):
    left, right = (image[:40, :50] for image in pair)
    pred = model.predict(left, right)
    assert pred.disparity.shape == (40, 50) and pred.occlusion.shape == (40, 50)
    assert pred.disparity_low_res.shape == (10, 13)
    assert np.isfinite(pred.disparity).all()
    assert ((pred.occlusion >= 0) & (pred.occlusion <= 1)).all()


def test_prediction_is_dict_like(baseline):
    assert baseline.keys() == ["disparity", "occlusion", "disparity_low_res"]
    assert list(baseline) == baseline.keys() and len(baseline) == 3
    assert "occlusion" in baseline and "depth" not in baseline
    assert baseline["disparity"] is not None
    np.testing.assert_array_equal(baseline["occlusion"], baseline.occlusion)
    as_dict = dict(baseline)
    assert set(as_dict) == {"disparity", "occlusion", "disparity_low_res"}
    with pytest.raises(KeyError, match="depth"):
        baseline["depth"]
    assert repr(baseline) == "Prediction(height=136, width=212, keys=['disparity', 'occlusion', 'disparity_low_res'])"


def test_model_attributes(model):
    assert model.num_layers == 2
    assert model.backend == "native"
    assert model.isa == cstr_rs.isa_levels()[-1]
    assert repr(model) == f"Model('{WEIGHTS}', backend='native', precision='f32', isa='{model.isa}', num_layers=2)"

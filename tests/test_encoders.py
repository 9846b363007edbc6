"""The autoencoder's training: the engine's kernels by hand = torch's autograd and Adam.step;
the compiled training of ``search: lean`` = the same to float32 rounding. Variant II's PCA
refitted per step from a sliding window's sums = sklearn's refit on the window."""

import pickle

import numpy as np
import pytest
import torch

from engine.autoencoder import AutoencoderEncoder
from engine.config import ExperimentConfig
from engine.encoders import PCAEncoder, WindowMoments
from engine.runner import configure_determinism
from reference.compression import Autoencoder


def pairs(rows: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(rows, 21)) * rng.uniform(0.05, 3.0, 21) + rng.normal(size=21)


def assert_same_tensors(a: dict, b: dict, rtol: float = 0.0) -> None:
    """b's tensors are a's bit for bit, or, with ``rtol``, within rtol of the largest magnitude
    of a's tensor."""
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict):
            assert_same_tensors(a[key], b[key], rtol)
        elif isinstance(a[key], torch.Tensor):
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            if rtol:
                assert float((a[key] - b[key]).abs().max()) <= rtol * float(a[key].abs().max()), key
            else:
                assert torch.equal(a[key], b[key]), key  # bit for bit (no NaNs here)
        else:
            assert a[key] == b[key], key


def test_a_checkpoint_of_torchs_adam_trains_on_bit_for_bit():
    """The engine's FusedAdam loads a checkpoint of torch.optim.Adam (the naive reference's, as
    runs stored before it checkpointed) and trains on to the weights of torch's optimiser."""
    configure_determinism()
    config = ExperimentConfig(ae_epochs=2)
    naive, engine = Autoencoder(config, seed=3), AutoencoderEncoder(config, seed=99)
    naive.train(pairs(600, seed=1), seed=5)
    assert isinstance(naive.optimizer, torch.optim.Adam)
    checkpoint = {  # the engine's layout, with torch's optimiser state
        "net": naive.net.state_dict(),
        "optimizer": naive.optimizer.state_dict(),
        "trained": naive.trained,
        "standardizer": (naive.standardise.mean, naive.standardise.scale),
    }
    engine.load_state_dict(pickle.loads(pickle.dumps(checkpoint)))
    for encoder in (naive, engine):
        encoder.train(pairs(900, seed=2), seed=6)
    assert_same_tensors(naive.net.state_dict(), engine.net.state_dict())
    assert_same_tensors(naive.optimizer.state_dict()["state"], engine.optimizer.state_dict()["state"])


@pytest.mark.parametrize(
    "overrides",
    [
        {},  # the thesis' net and batch
        {"standardize": True, "ae_hidden": 9, "latent_dim": 3, "ae_batch_size": 64, "ae_learning_rate": 3e-3},
    ],
)
def test_hand_written_training_is_autograd_and_adam_bit_for_bit(overrides):
    """Two episode ends in a row (Adam's state carries over), batches that leave a remainder of
    one row and of many: the same losses, weights and optimiser state, bit for bit."""
    configure_determinism()
    config = ExperimentConfig(ae_epochs=3, **overrides)
    engine, naive = AutoencoderEncoder(config, seed=7), Autoencoder(config, seed=7)
    assert_same_tensors(engine.net.state_dict(), naive.net.state_dict())
    steps = 0
    for episode, rows in enumerate((config.ae_batch_size * 2 + 1, 1_000)):
        data = pairs(rows, seed=episode)
        engine_losses, _ = engine.train(data, seed=10 + episode)
        naive_losses = naive.train(data, seed=10 + episode)
        assert engine_losses == naive_losses
        assert engine_losses[-1] < engine_losses[0]  # it does learn
        assert_same_tensors(engine.net.state_dict(), naive.net.state_dict())
        engine_opt, naive_opt = engine.optimizer.state_dict(), naive.optimizer.state_dict()
        (engine_group,), (naive_group,) = engine_opt["param_groups"], naive_opt["param_groups"]
        assert engine_group == {key: naive_group[key] for key in engine_group}  # torch's settings
        assert_same_tensors(engine_opt["state"], naive_opt["state"])
        steps += config.ae_epochs * -(-rows // config.ae_batch_size)  # minibatches so far
        assert [float(s["step"]) for s in engine_opt["state"].values()] == [steps] * 10
        np.testing.assert_array_equal(engine.encode(data), naive.encode(data))


@pytest.mark.parametrize("torch_exact", [True, False])
def test_training_continues_bit_for_bit_from_a_checkpoint(torch_exact):
    """A checkpoint taken between two episode ends (pickled, as the runner stores it) trains on
    to the weights and optimiser state of the uninterrupted encoder, either way of training."""
    configure_determinism()
    config = ExperimentConfig(ae_epochs=2)
    straight, resumed = AutoencoderEncoder(config, seed=3), AutoencoderEncoder(config, seed=99)
    straight.train(pairs(600, seed=1), seed=5, torch_exact=torch_exact)
    resumed.load_state_dict(pickle.loads(pickle.dumps(straight.state_dict())))
    for encoder in (straight, resumed):
        encoder.train(pairs(900, seed=2), seed=6, torch_exact=torch_exact)
    assert_same_tensors(straight.net.state_dict(), resumed.net.state_dict())
    assert_same_tensors(straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"])


@pytest.mark.parametrize(
    "overrides",
    [
        {},  # the thesis' net and batch
        {"standardize": True, "ae_hidden": 9, "latent_dim": 3, "ae_batch_size": 64, "ae_learning_rate": 3e-3},
    ],
)
def test_compiled_training_is_torchs_to_float32_rounding(overrides):
    """``torch_exact=False`` (search: lean) trains with engine.kernels.train_autoencoder: from
    the same weights, on the same minibatches, over two episode ends, the losses, the weights and
    Adam's moments stay within float32 rounding (grown over the steps) of torch's, Adam counts
    the same steps, and it does learn. Adam's update does not see a gradient's scale, but its
    first moment does (a wrong MSE scale would show there)."""
    configure_determinism()
    config = ExperimentConfig(ae_epochs=3, **overrides)
    compiled, torch_trained = AutoencoderEncoder(config, seed=7), AutoencoderEncoder(config, seed=7)
    for episode, rows in enumerate((config.ae_batch_size * 2 + 1, 1_000)):
        data = pairs(rows, seed=episode)
        compiled_losses, _ = compiled.train(data, seed=10 + episode, torch_exact=False)
        torch_losses, _ = torch_trained.train(data, seed=10 + episode)
        np.testing.assert_allclose(compiled_losses, torch_losses, rtol=1e-5)
        assert compiled_losses[-1] < compiled_losses[0]
        assert_same_tensors(torch_trained.net.state_dict(), compiled.net.state_dict(), rtol=1e-4)
        compiled_opt, torch_opt = compiled.optimizer.state_dict(), torch_trained.optimizer.state_dict()
        assert compiled_opt["param_groups"] == torch_opt["param_groups"]
        assert_same_tensors(torch_opt["state"], compiled_opt["state"], rtol=1e-3)
        assert [float(st["step"]) for st in compiled_opt["state"].values()] == [
            float(st["step"]) for st in torch_opt["state"].values()
        ]
        np.testing.assert_allclose(compiled.encode(data), torch_trained.encode(data), rtol=1e-3, atol=1e-4)


def test_compiled_training_gives_the_same_bits_again():
    """Reproducible on one machine: the same weights, data and seed train to the same bits."""
    config = ExperimentConfig(ae_epochs=2)
    first, again = AutoencoderEncoder(config, seed=2), AutoencoderEncoder(config, seed=2)
    data = pairs(700, seed=3)
    assert first.train(data, seed=4, torch_exact=False)[0] == again.train(data, seed=4, torch_exact=False)[0]
    assert_same_tensors(first.net.state_dict(), again.net.state_dict())
    assert_same_tensors(first.optimizer.state_dict()["state"], again.optimizer.state_dict()["state"])


def pair_stream(rows: int, seed: int) -> np.ndarray:
    """Pairs shaped like a run's: joint positions wandering over radians, velocities and actions
    of a tenth of a radian per second, some columns correlated."""
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.normal(0.0, 0.05, (rows, 7)), axis=0) + rng.normal(0.0, 1.0, 7)
    dq = rng.normal(0.0, 0.08, (rows, 7)) * rng.uniform(0.3, 1.5, 7)
    a = dq + rng.normal(0.0, 0.03, (rows, 7))
    return np.hstack([q, dq, a])


def components_of(encoder: PCAEncoder) -> tuple[np.ndarray, np.ndarray]:
    """(components (k, 21), variances (k,)) of a fitted map W = components.T / sqrt(variance)."""
    projection = encoder._projection
    variance = 1.0 / np.sum(projection * projection, axis=0)
    return (projection * np.sqrt(variance)).T, variance


@pytest.mark.parametrize("standardize", [False, True])
def test_the_per_step_pca_from_sliding_sums_is_sklearns_refit(standardize):
    """WindowMoments slid pair by pair (rebuilt afresh now and then, as at an episode end) and
    PCAEncoder.fit_moments, against sklearn's PCA refitted on the window (PCAEncoder.fit): at
    step after step, while the window grows and once it slides, below 210 pairs (sklearn's
    "auto" decomposes the pairs by SVD) and above (it decomposes the covariance), the components
    agree within 1e-9 with sklearn's sign convention (no alignment needed), the variances within
    1e-9 relative, the mean and the codes of the window within 1e-9."""
    config = ExperimentConfig(standardize=standardize)
    stream, size = pair_stream(900, seed=4), 400
    moments = WindowMoments(size)
    fast, reference = PCAEncoder(config), PCAEncoder(config)
    for t in range(config.latent_dim + 1, len(stream) + 1, 11):
        if t in (182, 589):
            moments.rebuild(stream[:t])
        moments.advance(stream[:t])
        window = stream[max(0, t - size) : t]
        assert moments.count == len(window)
        fast.fit_moments(moments)
        reference.fit(window)
        components, variance = components_of(fast)
        np.testing.assert_allclose(components, reference.pca.components_, rtol=0, atol=1e-9)
        np.testing.assert_allclose(variance, reference.pca.explained_variance_, rtol=1e-9)
        np.testing.assert_allclose(fast.standardizer.mean, reference.standardizer.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.standardizer.scale, reference.standardizer.scale, rtol=1e-12)
        np.testing.assert_allclose(fast.encode(window), reference.encode(window), rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            fast.encode(window), reference.pca.transform(reference.standardizer(window)), rtol=0, atol=1e-9
        )


def test_window_moments_slide_as_they_would_be_summed_afresh():
    """The sums slid over 1,000 pairs (every pair in, every pair 300 back out) equal the sums of
    the window afresh, to rounding; a buffer that shrank is refused."""
    stream = pair_stream(1_000, seed=5)
    slid, afresh = WindowMoments(300), WindowMoments(300)
    for t in range(1, 1_001, 37):
        slid.advance(stream[:t])
    slid.advance(stream)
    afresh.rebuild(stream)
    for a, b in zip(slid.mean_and_covariance(), afresh.mean_and_covariance(), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)
    with pytest.raises(ValueError, match="only grows"):
        slid.advance(stream[:10])

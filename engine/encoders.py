"""The two compressions of a 21-D (state, action) pair to ``latent_dim`` = 5 dimensions.

Variant I: a symmetric autoencoder (A.4, Tables A.3, A.4). Variant II: PCA (A.5, Table A.5).
Both take an optional standardisation of the pairs (not in the thesis; off by default).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from sklearn.decomposition import PCA
from torch import nn

from engine.config import N_JOINTS, PAIR_DIM, STATE_DIM, ExperimentConfig
from engine.kernels import (
    autoencoder_candidates,
    autoencoder_candidates_torch,
    pca_candidates,
    slide_moments,
    train_autoencoder,
)


@dataclass(frozen=True)
class CandidateEncoder:
    """Codes of (state, a) for the actions a (n, 7) of one search in one state -> (n, latent).
    ``kernel_args``, where there are any, are the same map for engine.kernels'
    ``encode_candidates``, so that a whole search can run compiled."""

    encode: Callable[[np.ndarray], np.ndarray]
    kernel_args: tuple | None = None

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        return self.encode(actions)


def _calling(kernel: Callable, args: tuple, latent: int, compiled: bool = True) -> CandidateEncoder:
    """A CandidateEncoder that calls ``kernel(*args, actions, out)``; ``compiled``: ``kernel`` is
    what engine.kernels' ``encode_candidates`` runs on ``args``."""

    def encode(actions: np.ndarray) -> np.ndarray:
        out = np.empty((len(actions), latent))
        kernel(*args, np.ascontiguousarray(actions, dtype=np.float64), out)
        return out

    return CandidateEncoder(encode, args if compiled else None)


class Standardizer:
    """z-score per column on the fitting data; the identity when standardisation is off."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.mean = np.zeros(PAIR_DIM)
        self.scale = np.ones(PAIR_DIM)

    def fit(self, pairs: np.ndarray) -> None:
        if self.enabled:
            self._set(pairs.mean(axis=0), pairs.std(axis=0))

    def fit_moments(self, mean: np.ndarray, variance: np.ndarray) -> None:
        """``fit`` from the fitting data's mean and (population) variance per column."""
        if self.enabled:
            self._set(mean, np.sqrt(variance))

    def _set(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean = mean
        self.scale = np.where(std > 0, std, 1.0)

    def __call__(self, pairs: np.ndarray) -> np.ndarray:
        return (pairs - self.mean) / self.scale if self.enabled else pairs


class WindowMoments:
    """The count, mean and covariance of the last ``size`` pairs of the replay buffer R, kept as
    sums about a shift while the window slides: the sufficient statistics of Variant II's PCA
    refit at every decision step (PCAEncoder.fit_moments), O(d^2) per pair that joins or leaves
    instead of O(size d^2) per refit.

    ``rebuild`` sums the window afresh, about its own mean (so the sums cancel little when the
    covariance is formed); ``advance`` then adds each pair that joins R and removes each that
    leaves the window, in order (engine.kernels.slide_moments). Both depend on R's pairs alone:
    a strategy rebuilds at every episode end and on a resume from a checkpoint, so a resumed run
    continues with the same bits as an uninterrupted one."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.end = 0  # the window is R[max(0, end - size) : end]
        self.shift = np.zeros(PAIR_DIM)
        self.total = np.zeros(PAIR_DIM)  # sum of (x - shift) over the window
        self.gram = np.zeros((PAIR_DIM, PAIR_DIM))  # sum of (x - shift)(x - shift)^T

    @property
    def count(self) -> int:
        return min(self.end, self.size)

    def rebuild(self, pairs: np.ndarray) -> None:
        """The sums over the last ``size`` rows of ``pairs`` (all of R), afresh."""
        window = pairs[max(0, len(pairs) - self.size) :]
        self.end = len(pairs)
        self.shift = window.mean(axis=0) if len(window) else np.zeros(PAIR_DIM)
        centred = window - self.shift
        self.total = centred.sum(axis=0)
        self.gram = centred.T @ centred

    def advance(self, pairs: np.ndarray) -> None:
        """Slide to the last ``size`` rows of ``pairs``: all of R, which has only grown since."""
        if len(pairs) < self.end:
            raise ValueError("the replay buffer only grows")
        slide_moments(pairs, self.end, len(pairs), self.size, self.shift, self.total, self.gram)
        self.end = len(pairs)

    def mean_and_covariance(self) -> tuple[np.ndarray, np.ndarray]:
        """The window's mean and covariance (divided by n - 1, as sklearn's PCA); n >= 2."""
        n = self.count
        if n < 2:
            raise ValueError("a covariance needs two pairs")
        mean = self.shift + self.total / n
        return mean, (self.gram - np.outer(self.total, self.total) / n) / (n - 1)


class PCAEncoder:
    """PCA, 5 whitened components, svd_solver "auto" (Table A.5): fitted by sklearn (``fit``: the
    naive reference and the evaluation), or the same map from a window's moments
    (``fit_moments``: the engine's refit at every decision step)."""

    def __init__(self, config: ExperimentConfig) -> None:
        self.config = config
        self.standardizer = Standardizer(config.standardize)
        self.pca: PCA | None = None

    def fit(self, pairs: np.ndarray) -> None:
        self.standardizer.fit(pairs)
        self.pca = PCA(n_components=self.config.latent_dim, whiten=True, random_state=0).fit(self.standardizer(pairs))
        # The fitted map as plain arrays: transform(x) = (x - mean) @ W, W = components.T / sqrt(var).
        self._mean = self.pca.mean_
        self._projection = self.pca.components_.T / np.sqrt(self.pca.explained_variance_)

    def fit_moments(self, moments: WindowMoments) -> None:
        """``fit`` on the pairs of ``moments``' window, from their mean and covariance: the
        arithmetic of sklearn's "covariance_eigh" solver (which its "auto" policy takes for a
        window of at least 10 x 21 pairs, and which decomposes the covariance where the others
        decompose the centred pairs: the same components, to rounding), its sign convention
        (each component's largest entry positive) and whitening. tests/test_encoders.py checks
        the components against sklearn's refit."""
        mean, covariance = moments.mean_and_covariance()
        if self.standardizer.enabled:  # the standardised pairs: mean 0, covariance C / (s s^T)
            n = moments.count
            self.standardizer.fit_moments(mean, np.diag(covariance) * ((n - 1) / n))
            scale = self.standardizer.scale
            mean, covariance = np.zeros(PAIR_DIM), covariance / np.outer(scale, scale)
        eigenvalues, vectors = np.linalg.eigh(covariance)  # ascending
        k = self.config.latent_dim
        variance = np.maximum(eigenvalues[::-1][:k], 0.0)  # sklearn clips rounding below 0
        components = vectors[:, ::-1][:, :k].T
        components *= np.sign(components[np.arange(k), np.argmax(np.abs(components), axis=1)])[:, None]
        self.pca = None  # no sklearn model behind this map (reconstruct needs ``fit``)
        self._mean = mean
        self._projection = components.T / np.sqrt(variance)

    def encode(self, pairs: np.ndarray) -> np.ndarray:
        return (self.standardizer(pairs) - self._mean) @ self._projection

    def candidate_encoder(self, state: np.ndarray) -> CandidateEncoder:
        """Codes of (``state``, a) for the actions a of one search. PCA is affine, so the
        state's share, (s - mean_s) W_s, is computed once per decision step, not per population."""
        s_dim = state.size
        pair = np.concatenate([state, np.zeros(PAIR_DIM - s_dim)])
        centred = self.standardizer(pair) - self._mean  # its action half: (0 - m_a) / sc_a - mean_a
        offset = centred[:s_dim] @ self._projection[:s_dim] + centred[s_dim:] @ self._projection[s_dim:]
        action_projection = np.ascontiguousarray(self._projection[s_dim:] / self.standardizer.scale[s_dim:, None])
        return _calling(pca_candidates, (offset, action_projection), self.config.latent_dim)

    def reconstruct(self, pairs: np.ndarray) -> np.ndarray:
        assert self.pca is not None
        x = self.pca.inverse_transform(self.pca.transform(self.standardizer(pairs)))
        return x * self.standardizer.scale + self.standardizer.mean if self.config.standardize else x


class AutoencoderNet(nn.Module):
    """21 -> 16 -> 5 -> 16 -> 21 with PReLU (A.4). The code and the output are linear: the thesis
    names no output activation, and a bounded one could not reproduce unbounded pairs."""

    def __init__(self, hidden: int, latent: int) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(PAIR_DIM, hidden), nn.PReLU(), nn.Linear(hidden, latent))
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.PReLU(), nn.Linear(hidden, PAIR_DIM))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))


_MEAN = 1  # torch's reduction enum for "mean" (torch.nn._reduction.get_enum("mean"))


class _FusedAdam:
    """``torch.optim.Adam(fused=True).step()`` on given gradients: the state it would create, the
    step it would count, its fused kernel with the group's settings. The state stays the
    optimiser's (its ``state_dict`` checkpoints a run as before). All parameters share one step
    count, so it is counted once per minibatch and written back to each one's on ``close``."""

    def __init__(self, optimizer: torch.optim.Adam) -> None:
        (group,) = optimizer.param_groups
        if not group["fused"] or group["amsgrad"] or group["weight_decay"] or group["maximize"]:
            raise ValueError("only fused Adam without amsgrad, weight decay or maximize is written out")
        self.group, self.params = group, group["params"]
        for p in self.params:
            state = optimizer.state[p]
            if not state:  # Adam's _init_group for a fused optimiser
                state["step"] = torch.zeros((), dtype=torch.float32)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        states = [optimizer.state[p] for p in self.params]
        self.exp_avgs = [st["exp_avg"] for st in states]
        self.exp_avg_sqs = [st["exp_avg_sq"] for st in states]
        self._steps = [st["step"] for st in states]
        if any(not torch.equal(step, self._steps[0]) for step in self._steps):
            raise ValueError("the parameters' Adam step counts differ")
        self.step_count = self._steps[0].clone()

    def step(self, grads: list[torch.Tensor]) -> None:
        """One Adam step with ``grads``, in the order of the optimiser's parameters."""
        g = self.group
        self.step_count.add_(1)
        torch._fused_adam_(
            self.params,
            grads,
            self.exp_avgs,
            self.exp_avg_sqs,
            [],
            [self.step_count] * len(self.params),
            amsgrad=False,
            lr=g["lr"],
            beta1=g["betas"][0],
            beta2=g["betas"][1],
            weight_decay=0.0,
            eps=g["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )

    def close(self) -> None:
        for step in self._steps:
            step.copy_(self.step_count)


class AutoencoderEncoder:
    """The autoencoder with its Adam optimiser, trained on all pairs at each episode end."""

    def __init__(self, config: ExperimentConfig, seed: int) -> None:
        self.config = config
        self.standardizer = Standardizer(config.standardize)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = AutoencoderNet(config.ae_hidden, config.latent_dim)
        self.optimizer = torch.optim.Adam(
            self.net.parameters(),
            lr=config.ae_learning_rate,
            betas=(config.ae_beta1, config.ae_beta2),
            eps=config.ae_eps,
            fused=True,  # one kernel per parameter update instead of a dozen small ops
        )
        self.trained = False
        self._compiled_checked: bool | None = None  # compiled_matches_torch for the current weights

    def train(self, pairs: np.ndarray, seed: int, torch_exact: bool = True) -> tuple[list[float], float]:
        """``ae_epochs`` epochs of minibatch Adam on MSE (Eq. 5.3); mean loss per epoch, seconds.
        ``torch_exact``: torch's kernels, autograd's weights bit for bit (``search: cma``, which
        must choose the naive reference's actions). Without (``search: lean``): the compiled
        training (engine.kernels.train_autoencoder), the same minibatches and Adam steps, its
        weights torch's to float32 rounding, without torch's per-kernel calls."""
        start = time.perf_counter()
        self.standardizer.fit(pairs)
        x = torch.from_numpy(self.standardizer(pairs).astype(np.float32))
        generator = torch.Generator().manual_seed(seed)
        orders = (torch.randperm(len(x), generator=generator) for _ in range(self.config.ae_epochs))
        self.net.train()
        losses = self._train_torch(x, orders) if torch_exact else self._train_compiled(x, orders)
        self.net.eval()
        self.trained = True
        self._compiled_checked = None
        return losses, time.perf_counter() - start

    def _train_torch(self, x: torch.Tensor, orders: Iterator[torch.Tensor]) -> list[float]:
        batch, losses = self.config.ae_batch_size, []
        with self._minibatch_steps() as minibatch_step:
            for order in orders:
                shuffled = x[order]  # one gather per epoch
                total = 0.0
                for i in range(0, len(x), batch):
                    xb = shuffled[i : i + batch]
                    total += minibatch_step(xb).item() * len(xb)
                losses.append(total / len(x))
        return losses

    def _train_compiled(self, x: torch.Tensor, orders: Iterator[torch.Tensor]) -> list[float]:
        """engine.kernels.train_autoencoder on the net's parameters and the optimiser's state,
        in place (so ``state_dict`` checkpoints it as the torch training's)."""
        adam = _FusedAdam(self.optimizer)
        if len(adam.params) != 10 or any(a is not p for a, p in zip(adam.params, self.net.parameters(), strict=False)):
            raise ValueError("the optimiser must hold the net's ten parameters, in their order")

        def arrays(tensors: list[torch.Tensor]) -> tuple[np.ndarray, ...]:
            return tuple(t.detach().numpy() for t in tensors)  # views: the kernel writes the tensors

        g = adam.group
        try:
            losses, steps = train_autoencoder(
                x.numpy(),
                torch.stack(list(orders)).numpy(),
                self.config.ae_batch_size,
                arrays(adam.params),
                arrays(adam.exp_avgs),
                arrays(adam.exp_avg_sqs),
                int(adam.step_count),
                g["lr"],
                *g["betas"],
                g["eps"],
            )
            adam.step_count.fill_(steps)
        finally:
            adam.close()
        return losses.tolist()

    @contextmanager
    def _minibatch_steps(self) -> Iterator[Callable[[torch.Tensor], torch.Tensor]]:
        """Yields the step xb -> loss: one Adam step on MSE(net(xb), xb).

        It is the textbook step (``zero_grad``; ``loss_fn(net(xb), xb).backward()``;
        ``optimizer.step()``: benchmarks/naive.py's ``AutogradAutoencoder``) written out as the
        kernels that step runs, bit for bit (tests/test_encoders.py), without the autograd graph
        and ``Adam.step``'s per-call Python, which were half of a minibatch's cost. Forward:
        ``nn.Linear`` on a 2-D input is ``addmm(b, h, W^T)``, ``nn.PReLU`` is ``_prelu_kernel``,
        ``nn.MSELoss`` is ``mse_loss``. Backward (ATen's derivatives.yaml, W^T column-major, h
        row-major): dW = g^T h, db = g summed to b's shape, dh = g W; PReLU's backward kernel,
        the slope's gradient summed to its shape; MSE's ``mse_loss_backward`` of 1."""
        modules = [*self.net.encoder, *self.net.decoder]
        if any(not (isinstance(m, nn.PReLU) or isinstance(m, nn.Linear) and m.bias is not None) for m in modules):
            raise TypeError("the hand-written backward covers nn.Linear with a bias and nn.PReLU")
        # (weight, its transpose, bias) of a Linear, (slope, None, None) of a PReLU
        layers = [
            (m.weight, m.weight.t(), m.bias) if isinstance(m, nn.Linear) else (m.weight, None, None) for m in modules
        ]
        adam = _FusedAdam(self.optimizer)
        mse, mse_backward, prelu_backward = (
            torch._C._nn.mse_loss,
            torch.ops.aten.mse_loss_backward,
            torch.ops.aten._prelu_kernel_backward,
        )
        d_loss = torch.ones((), dtype=layers[0][0].dtype)  # backward()'s seed, ones_like(loss)

        def step(xb: torch.Tensor) -> torch.Tensor:
            inputs, h = [], xb
            for weight, weight_t, bias in layers:
                inputs.append(h)
                h = torch._prelu_kernel(h, weight) if bias is None else torch.addmm(bias, h, weight_t)
            loss = mse(h, xb, _MEAN)
            grad = mse_backward(d_loss, h, xb, _MEAN)
            grads = {}
            for (weight, _, bias), h in zip(reversed(layers), reversed(inputs), strict=False):
                if bias is None:
                    grad, slope = prelu_backward(grad, h, weight)
                    grads[weight] = slope.sum_to_size(weight.shape)
                else:
                    grads[weight] = grad.t().mm(h)
                    grads[bias] = grad.sum_to_size(bias.shape)
                    if h is not xb:  # the input needs no gradient
                        grad = grad.mm(weight)
            adam.step([grads[p] for p in adam.params])
            return loss

        try:
            with torch.no_grad():
                yield step
        finally:
            adam.close()

    @torch.inference_mode()
    def encode(self, pairs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(self.standardizer(pairs).astype(np.float32))
        return self.net.encoder(x).numpy().astype(np.float64)

    def candidate_encoder(self, state: np.ndarray, torch_codes: bool = True) -> CandidateEncoder:
        """Codes of (``state``, a) for the actions a of one search (it runs 50 times per decision
        step): the float32 forward pass, compiled (engine.kernels.autoencoder_candidates).
        ``torch_codes``: they must be ``encode``'s bit for bit (``search: cma``, which must choose
        the naive reference's actions); the compiled pass is that only where it is torch's
        arithmetic with these weights on the machine it runs on (``compiled_matches_torch``), elsewhere
        they go through torch's kernels. Without (``search: lean``) the compiled pass serves on
        any machine: its codes are then torch's to float32 rounding (as PCA's candidate codes
        are ``encode``'s to float64 rounding)."""
        s_dim = state.size
        state_row = self._standardize_columns(state, slice(0, s_dim)).astype(np.float32)
        args, latent = self._kernel_args(state_row), self.config.latent_dim
        if not torch_codes or self.compiled_matches_torch():
            return _calling(autoencoder_candidates, args, latent)
        return _calling(autoencoder_candidates_torch, args, latent, compiled=False)

    def _kernel_args(self, state_row: np.ndarray) -> tuple:
        """The encoder's arrays as engine.kernels.autoencoder_candidates takes them (views of
        the weights, so valid until the next training)."""
        linear_in, prelu, linear_out = self.net.encoder
        st, s_dim = self.standardizer, state_row.size
        return (
            state_row,
            st.mean[s_dim:],
            st.scale[s_dim:],
            st.enabled,
            *(
                t.detach().numpy()
                for t in (linear_in.weight, linear_in.bias, prelu.weight, linear_out.weight, linear_out.bias)
            ),
        )

    def compiled_matches_torch(self) -> bool:
        """Whether the compiled encoder gives torch's codes bit for bit with the current weights:
        it does where MKL's sgemm sums each output as one FMA chain in order. Its kernels for
        other instruction sets may not: some sum the 16 -> 5 layer in lanes of separate
        multiplies and adds, and the 21 -> 16 layer of 2-3 rows in yet another order
        (benchmarks/results/history.md names the machines).
        Checked on random rows (any other summation order differs on most of them) once per
        training."""
        if self._compiled_checked is None:
            rng = np.random.default_rng(0)
            matches = True
            for rows in (1, 2, 5, self.config.cma_popsize):  # about as large as pairs (rad, rad/s)
                args = self._kernel_args(rng.normal(0.0, 2.0, STATE_DIM).astype(np.float32))
                actions = rng.normal(0.0, 0.2, (rows, N_JOINTS))
                codes = [
                    _calling(kernel, args, self.config.latent_dim)(actions)
                    for kernel in (autoencoder_candidates, autoencoder_candidates_torch)
                ]
                matches &= np.array_equal(*codes)
            self._compiled_checked = bool(matches)
        return self._compiled_checked

    def _standardize_columns(self, values: np.ndarray, columns: slice) -> np.ndarray:
        """The standardiser on some of a pair's columns (the identity when it is off)."""
        st = self.standardizer
        return (values - st.mean[columns]) / st.scale[columns] if st.enabled else values

    @torch.inference_mode()
    def reconstruct(self, pairs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(self.standardizer(pairs).astype(np.float32))
        y = self.net(x).numpy().astype(np.float64)
        return y * self.standardizer.scale + self.standardizer.mean if self.config.standardize else y

    def state_dict(self) -> dict[str, Any]:
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "trained": self.trained,
            "standardizer": (self.standardizer.mean, self.standardizer.scale),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.trained = state["trained"]
        self.standardizer.mean, self.standardizer.scale = state["standardizer"]
        self.net.eval()
        self._compiled_checked = None

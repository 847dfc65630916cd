"""The neural NLOS detectors: the paper's attention-enhanced LSTM and the LSTM baseline.

Both read the five-feature sequences of :mod:`gate.features` and predict, per
observation, p(NLOS) and the pseudorange error (paper eq. 7). Both are trained as in the
paper's Sec. III-C: Adam, a multi-step learning-rate schedule, MSE loss on the NLOS
output and L1 loss on the error (:func:`fit_network`).

``attn_lstm`` (paper Sec. III-B, Fig. 3), per epoch with S satellites and T steps:

1. a 2-layer LSTM runs over each satellite's sequence (shared weights): outputs
   ``(S, T, H)`` and final states ``(h, c)``;
2. one fully connected layer maps the LSTM outputs of all satellites to the contextual
   features from which keys and values are taken, and (the same layer) the target
   satellite's to its queries;
3. multi-head attention across the satellites of the epoch, at every step, with a padding
   mask for the slots of absent satellites: ``(S, T, H)`` spatially weighted features;
4. a Bi-LSTM header over the T attended features of the target satellite, both directions
   initialised with the target's final LSTM state ``(h, c)``;
5. its final outputs (forward and backward, 2H) concatenated with the target's final LSTM
   features (H);
6. two MLPs with three ReLU hidden layers: p(NLOS) (sigmoid) and the pseudorange error.

Ablations (paper Table VI): ``attention=False`` feeds the Bi-LSTM the target's own
projected LSTM features (no cross-satellite context); ``bilstm=False`` replaces the Bi-LSTM
by a unidirectional LSTM with the same initialisation.

``lstm``: the baseline of G. Zhang et al. (IEEE Sensors J. 21(18), 2021) as the paper
describes it: a fully connected layer per step, an LSTM over the window, and fully
connected output layers for visibility and error; each satellite on its own. Its heads
are the same three-hidden-layer MLPs, so the two networks differ only in the
cross-satellite attention and the Bi-LSTM header.

Every satellite of an epoch is a target at once: the LSTMs run on the flat ``(n, T, 5)``
sequences of real observations only; the attention scatters them into padded
``(B, S, T, H)`` epoch slots. The estimators (:class:`AttnLstmClassifier`,
:class:`LstmClassifier`) follow scikit-learn's conventions: parameters in ``__init__``,
``fit`` returns ``self``, learned state ends in ``_``.
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Callable

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from gate.features import N_FEATURES, FeatureScaler, pack_groups
from gate.onnx_graph import ONNX_EXPORTER_OPS, onnx_session, run_epoch_graph, stored_graph_problem  # noqa: F401 (re-exported)
from plumbing.errors import FgoError, InputError

__all__ = ["AttnLstmNet", "LstmNet", "AttnLstmClassifier", "LstmClassifier", "NetEstimator", "mlp"]

logger = logging.getLogger(__name__)

def mlp(n_in: int, n_hidden: int, n_out: int = 1, n_layers: int = 3) -> nn.Sequential:
    """``n_layers`` hidden ReLU layers of ``n_hidden`` units, then a linear output."""
    layers: list[nn.Module] = []
    d = n_in
    for _ in range(n_layers):
        layers += [nn.Linear(d, n_hidden), nn.ReLU()]
        d = n_hidden
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


class AttnLstmNet(nn.Module):
    """The paper's network (see the module docstring).

    forward(x, g, s, n_groups, n_slots) with x ``(n, T, F)`` the normalised sequences of n
    observations, ``g``/``s`` ``(n,)`` their epoch and slot within the epoch; returns
    ``(logit, error)`` each ``(n,)`` (error in units of the estimator's error scale).
    """

    def __init__(self, n_features: int = N_FEATURES, hidden_size: int = 32, n_heads: int = 4,
                 mlp_hidden: int = 64, attention: bool = True, bilstm: bool = True):
        super().__init__()
        self.hidden_size = hidden_size
        self.attention = attention
        self.bilstm = bilstm
        self.lstm = nn.LSTM(n_features, hidden_size, num_layers=2, batch_first=True)
        self.context = nn.Linear(hidden_size, hidden_size)  # the shared FC: keys, values and queries
        self.attn = nn.MultiheadAttention(hidden_size, n_heads, batch_first=True) if attention else None
        self.header = nn.LSTM(hidden_size, hidden_size, num_layers=1, batch_first=True, bidirectional=bilstm)
        n_cat = hidden_size * (3 if bilstm else 2)
        self.cls_head = mlp(n_cat, mlp_hidden)
        self.err_head = mlp(n_cat, mlp_hidden)

    def forward(self, x: torch.Tensor, g: torch.Tensor, s: torch.Tensor, n_groups: int,
                n_slots: int) -> tuple[torch.Tensor, torch.Tensor]:
        n, T, _ = x.shape
        H = self.hidden_size
        out, (h, c) = self.lstm(x)                       # (n, T, H), (2, n, H)
        z = self.context(out)                            # (n, T, H)
        if self.attn is not None:
            slots = z.new_zeros((n_groups, n_slots, T, H))
            slots[g, s] = z
            present = torch.zeros((n_groups, n_slots), dtype=torch.bool, device=x.device)
            present[g, s] = True
            # attention across satellites at every step: (B*T, S, H) with padded slots masked
            q = slots.permute(0, 2, 1, 3).reshape(n_groups * T, n_slots, H)
            pad = (~present).repeat_interleave(T, dim=0)
            a, _ = self.attn(q, q, q, key_padding_mask=pad, need_weights=False)
            z = a.reshape(n_groups, T, n_slots, H).permute(0, 2, 1, 3)[g, s]   # (n, T, H)
        h0 = h[-1:].contiguous()
        c0 = c[-1:].contiguous()
        if self.bilstm:
            h0, c0 = h0.expand(2, n, H).contiguous(), c0.expand(2, n, H).contiguous()
        y, _ = self.header(z, (h0, c0))
        if self.bilstm:
            head_in = torch.cat([y[:, -1, :H], y[:, 0, H:], out[:, -1]], dim=1)
        else:
            head_in = torch.cat([y[:, -1], out[:, -1]], dim=1)
        return self.cls_head(head_in).squeeze(1), self.err_head(head_in).squeeze(1)

    def _attend_epoch(self, z: torch.Tensor) -> torch.Tensor:
        """The attention module's computation for one unpadded epoch ``z`` (n, T, H), written
        out with its own weights: ``nn.MultiheadAttention``'s argument checks cost more than
        the arithmetic at n ≈ 20."""
        n, T, H = z.shape
        heads = self.attn.num_heads
        qkv = nn.functional.linear(z.transpose(0, 1), self.attn.in_proj_weight, self.attn.in_proj_bias)
        q, k, v = (t.reshape(T, n, heads, H // heads).transpose(1, 2) for t in qkv.chunk(3, dim=-1))
        o = nn.functional.scaled_dot_product_attention(q, k, v)           # (T, heads, n, H/heads)
        o = self.attn.out_proj(o.transpose(1, 2).reshape(T, n, H))
        return o.transpose(0, 1)

    def forward_epoch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` for the n satellites of one epoch ``x`` (n, T, F): no padding, no
        scatter (the gates' per-epoch path)."""
        n, T, _ = x.shape
        H = self.hidden_size
        out, (h, c) = self.lstm(x)
        z = self.context(out)
        if self.attn is not None:
            z = self._attend_epoch(z)
        h0 = h[-1:]
        c0 = c[-1:]
        if self.bilstm:
            h0, c0 = h0.expand(2, n, H).contiguous(), c0.expand(2, n, H).contiguous()
        y, _ = self.header(z, (h0.contiguous(), c0.contiguous()))
        if self.bilstm:
            head_in = torch.cat([y[:, -1, :H], y[:, 0, H:], out[:, -1]], dim=1)
        else:
            head_in = torch.cat([y[:, -1], out[:, -1]], dim=1)
        return self.cls_head(head_in).squeeze(1), self.err_head(head_in).squeeze(1)


class LstmNet(nn.Module):
    """The LSTM baseline (G. Zhang et al. 2021): FC per step, 2-layer LSTM, MLP heads.

    Same call signature as :class:`AttnLstmNet`; ``g``, ``s`` and the epoch sizes are ignored
    (every satellite on its own).
    """

    def __init__(self, n_features: int = N_FEATURES, hidden_size: int = 32, mlp_hidden: int = 64,
                 lstm_layers: int = 2):
        super().__init__()
        self.hidden_size = hidden_size
        self.embed = nn.Sequential(nn.Linear(n_features, hidden_size), nn.ReLU())
        self.lstm = nn.LSTM(hidden_size, hidden_size, num_layers=lstm_layers, batch_first=True)
        self.cls_head = mlp(hidden_size, mlp_hidden)
        self.err_head = mlp(hidden_size, mlp_hidden)

    def forward(self, x: torch.Tensor, g: torch.Tensor, s: torch.Tensor, n_groups: int,
                n_slots: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_epoch(x)

    def forward_epoch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-satellite outputs of ``x`` (n, T, F) (one epoch or many: no context)."""
        out, _ = self.lstm(self.embed(x))
        f = out[:, -1]
        return self.cls_head(f).squeeze(1), self.err_head(f).squeeze(1)


class _native_rnn:
    """Run LSTMs on torch's native CPU kernels instead of oneDNN's for a moment.

    oneDNN re-lays out the LSTM weights on every call, which for one epoch's ~20 sequences of
    5 steps costs more than the arithmetic (measured: ~0.1 ms of ~1 ms per epoch). The switch
    is torch's process-wide flag, restored on exit; it is what ``torch.backends.mkldnn.flags``
    sets, without that context manager's 5 µs of bookkeeping.
    """

    _get = getattr(torch._C, "_get_mkldnn_enabled", None)
    _set = getattr(torch._C, "_set_mkldnn_enabled", None)

    def __enter__(self):
        self.prev = self._get() if self._get is not None else None
        if self.prev is not None:
            self._set(False)

    def __exit__(self, *exc):
        if self.prev is not None:
            self._set(self.prev)
        return False


class _EpochForward(nn.Module):
    """``net.forward_epoch`` as a module's ``forward`` (what the ONNX exporter traces)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net.forward_epoch(x)


# --------------------------------------------------------------------------- estimators

class NetEstimator:
    """Shared training and inference of the two networks (scikit-learn conventions).

    Parameters
    ----------
    hidden_size : LSTM width H.
    mlp_hidden : width of the heads' hidden layers.
    epochs : passes over the training epochs (receiver epochs are the samples: all
        satellites of one epoch go through the network together).
    batch_size : receiver epochs per optimisation step.
    lr : Adam learning rate; ``milestones`` (fractions of ``epochs``) and ``gamma``: the
        multi-step schedule (lr × gamma at each milestone).
    weight_decay : Adam L2 penalty.
    error_weight : weight of the L1 error loss against the NLOS MSE loss.
    error_scale_m : the error head predicts error / error_scale_m (keeps both losses O(1)).
    azimuth_augment : rotate all azimuths of a training epoch by one random angle (per
        epoch and pass): the street grid's orientation is then unknown to the network,
        which must read blockage from the satellites' relative geometry instead of
        memorising the orientations of the training cities.
    seed : torch and shuffling seed.
    n_threads : torch CPU threads.
    """

    kind = "net"
    predicts_error = True

    def __init__(self, *, hidden_size: int = 32, mlp_hidden: int = 64, epochs: int = 30, batch_size: int = 32,
                 lr: float = 2e-3, milestones: tuple[float, ...] = (0.6, 0.85), gamma: float = 0.1,
                 weight_decay: float = 0.0, error_weight: float = 0.2, error_scale_m: float = 10.0,
                 azimuth_augment: bool = True, seed: int = 0, n_threads: int = 2):
        self.hidden_size = hidden_size
        self.mlp_hidden = mlp_hidden
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.milestones = milestones
        self.gamma = gamma
        self.weight_decay = weight_decay
        self.error_weight = error_weight
        self.error_scale_m = error_scale_m
        self.azimuth_augment = azimuth_augment
        self.seed = seed
        self.n_threads = n_threads

    # -- parameters (the get_params of scikit-learn, enough for saving) ---------------
    def get_params(self) -> dict:
        import inspect

        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        return {k: getattr(self, k) for k in names}

    def _build(self) -> nn.Module:
        raise NotImplementedError

    # -- fitting -------------------------------------------------------------------------
    def fit(self, X: NDArray, y: NDArray, *, groups: NDArray, error_m: NDArray | None = None,
            X_val: NDArray | None = None, y_val: NDArray | None = None, groups_val: NDArray | None = None,
            error_val_m: NDArray | None = None, sample_weight: NDArray | None = None,
            init: "NetEstimator | None" = None, refit_scaler: bool = False,
            progress: Callable[[int, int, dict], None] | None = None) -> "NetEstimator":
        """Train on sequences ``X`` (n, T, 5) in physical units with labels ``y`` (n,) (1 NLOS,
        0 LOS, −1 unknown: no classification loss) and epoch ids ``groups`` (n,).

        ``error_m`` (n,) is the labelled pseudorange error (NaN: no error loss). With a
        validation set the weights of the epoch with the lowest validation loss are kept;
        ``history_`` holds the loss curves. ``progress(epoch, epochs, stats)`` is called
        after every epoch.

        ``sample_weight`` (n,) ≥ 0 weighs each observation in both losses (a weighted mean
        per batch; None: the plain mean). ``init``: a fitted estimator of the same network
        whose weights training starts from (fine-tuning); its feature scaler is kept unless
        ``refit_scaler`` (then the inputs are normalised by this data's statistics, which the
        learned weights did not see). The validation loss is unweighted.
        """
        X = np.asarray(X)
        if X.ndim != 3 or X.shape[2] != N_FEATURES:
            raise InputError(f"X must have shape (n, T, {N_FEATURES}), got {X.shape}")
        torch.set_num_threads(int(self.n_threads))
        torch.manual_seed(int(self.seed))
        rng = np.random.default_rng(int(self.seed))
        self.scaler_ = FeatureScaler.fit(X) if init is None or refit_scaler else init.scaler_
        self.n_steps_ = int(X.shape[1])
        self.net_ = self._build()
        if init is not None:
            if int(init.n_steps_) != self.n_steps_:
                raise InputError(f"the initial {init.kind} model reads windows of {init.n_steps_} steps, "
                                 f"the training features have {self.n_steps_}")
            try:
                self.net_.load_state_dict(init.net_.state_dict())
            except RuntimeError as err:
                raise InputError(f"the initial model's weights do not fit this {self.kind} network: "
                                 f"{str(err).splitlines()[0]}") from None
        # new weights: any earlier inference graph or compiled path is stale
        self.onnx_epoch_, self._ort, self._epoch_fn = None, None, None
        train = _Packed.build(self.scaler_(X), y, groups, error_m, self.error_scale_m, sample_weight)
        val = None
        if X_val is not None and len(X_val):
            val = _Packed.build(self.scaler_(X_val), y_val, groups_val, error_val_m, self.error_scale_m)
        opt = torch.optim.Adam(self.net_.parameters(), lr=float(self.lr), weight_decay=float(self.weight_decay))
        ms = sorted({max(1, int(round(f * self.epochs))) for f in self.milestones})
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=ms, gamma=float(self.gamma))
        hist: dict[str, list[float]] = {"train_loss": [], "train_cls": [], "train_err": [], "val_loss": [],
                                        "val_cls": [], "val_err": [], "val_f1": [], "lr": [], "seconds": []}
        best_loss, best_state, best_epoch = np.inf, None, -1
        t_start = time.perf_counter()
        for ep in range(int(self.epochs)):
            self.net_.train()
            order = rng.permutation(train.n_groups)
            tot = np.zeros(3)
            for b0 in range(0, order.size, int(self.batch_size)):
                batch = order[b0:b0 + int(self.batch_size)]
                b = train.batch(batch)
                if self.azimuth_augment:
                    b.x = self._rotate_azimuth(b.x, b.g, batch.size, rng)
                loss, l_cls, l_err = self._loss(b)
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.net_.parameters(), 5.0)
                opt.step()
                tot += [loss.item() * batch.size, l_cls * batch.size, l_err * batch.size]
            hist["lr"].append(opt.param_groups[0]["lr"])
            sched.step()
            tot /= max(train.n_groups, 1)
            hist["train_loss"].append(float(tot[0]))
            hist["train_cls"].append(float(tot[1]))
            hist["train_err"].append(float(tot[2]))
            stats = {"loss": float(tot[0])}
            if val is not None:
                vl, vc, ve, vf1 = self._evaluate(val)
                for k, v in zip(("val_loss", "val_cls", "val_err", "val_f1"), (vl, vc, ve, vf1)):
                    hist[k].append(v)
                stats.update(val_loss=vl, val_f1=vf1)
                if vl < best_loss:
                    best_loss, best_epoch = vl, ep
                    best_state = copy.deepcopy(self.net_.state_dict())
            hist["seconds"].append(time.perf_counter() - t_start)
            if progress is not None:
                progress(ep + 1, int(self.epochs), stats)
        if best_state is not None:
            self.net_.load_state_dict(best_state)
        self.best_epoch_ = best_epoch if best_state is not None else int(self.epochs) - 1
        self.history_ = hist
        self.net_.eval()
        return self

    def _rotate_azimuth(self, x: torch.Tensor, g: torch.Tensor, n_groups: int, rng: np.random.Generator) -> torch.Tensor:
        """Normalised sequences with every epoch's azimuths turned by one random angle."""
        mean, std = float(self.scaler_.mean[1]), float(self.scaler_.std[1])
        turn = torch.from_numpy(rng.uniform(0.0, 2.0 * np.pi, n_groups).astype(np.float32))[g]
        az = torch.remainder(x[:, :, 1] * std + mean + turn[:, None], 2.0 * np.pi)
        x = x.clone()
        x[:, :, 1] = (az - mean) / std
        return x

    def _loss(self, b: "_Batch") -> tuple[torch.Tensor, float, float]:
        logit, err = self.net_(b.x, b.g, b.s, b.n_groups, b.n_slots)
        p = torch.sigmoid(logit)
        lab = b.y >= 0
        has_e = torch.isfinite(b.e)
        if b.w is None:
            l_cls = ((p[lab] - b.y[lab]) ** 2).mean() if bool(lab.any()) else p.sum() * 0.0
            l_err = (err[has_e] - b.e[has_e]).abs().mean() if bool(has_e.any()) else err.sum() * 0.0
        else:
            l_cls = _weighted_mean((p[lab] - b.y[lab]) ** 2, b.w[lab], p)
            l_err = _weighted_mean((err[has_e] - b.e[has_e]).abs(), b.w[has_e], err)
        loss = l_cls + float(self.error_weight) * l_err
        return loss, float(l_cls.detach()), float(l_err.detach())

    def _evaluate(self, val: "_Packed") -> tuple[float, float, float, float]:
        self.net_.eval()
        n_tot, tot = 0, np.zeros(3)
        tp = fp = fn = 0
        with torch.inference_mode():
            for b0 in range(0, val.n_groups, 256):
                idx = np.arange(b0, min(b0 + 256, val.n_groups))
                b = val.batch(idx)
                loss, l_cls, l_err = self._loss(b)
                tot += [loss.item() * idx.size, l_cls * idx.size, l_err * idx.size]
                n_tot += idx.size
                logit, _ = self.net_(b.x, b.g, b.s, b.n_groups, b.n_slots)
                pred = logit > 0
                lab = b.y >= 0
                yt = b.y > 0.5
                tp += int((pred & yt & lab).sum())
                fp += int((pred & ~yt & lab).sum())
                fn += int((~pred & yt & lab).sum())
        self.net_.train()
        tot /= max(n_tot, 1)
        f1 = 2 * tp / max(2 * tp + fp + fn, 1)
        return float(tot[0]), float(tot[1]), float(tot[2]), float(f1)

    # -- inference -----------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "net_"):
            raise FgoError(f"{type(self).__name__} is not fitted")

    def _forward(self, X: NDArray, groups: NDArray | None) -> tuple[NDArray, NDArray]:
        self._check_fitted()
        X = np.asarray(X)
        n = X.shape[0]
        if n == 0:
            return np.zeros(0), np.zeros(0)
        grp = np.zeros(n, np.int64) if groups is None else np.asarray(groups)
        g, s, uniq, s_max = pack_groups(grp)
        Z = torch.from_numpy(self.scaler_(X))
        out_p = np.empty(n)
        out_e = np.empty(n)
        # chunks of whole epochs keep the padded attention tensors small
        order = np.argsort(g, kind="stable")
        bounds = np.searchsorted(g[order], np.arange(0, uniq.size + 512, 512))
        with torch.inference_mode():
            for a, b in zip(bounds[:-1], bounds[1:]):
                if a == b:
                    continue
                rows = order[a:b]
                gg = g[rows] - g[rows].min()
                logit, err = self.net_(Z[rows], torch.from_numpy(gg), torch.from_numpy(s[rows]),
                                       int(gg.max()) + 1, s_max)
                out_p[rows] = torch.sigmoid(logit).numpy()
                out_e[rows] = err.numpy() * float(self.error_scale_m)
        return out_p, out_e

    def predict_proba(self, X: NDArray, *, groups: NDArray | None = None) -> NDArray[np.float64]:
        """(n, 2) probabilities of LOS and NLOS. ``groups`` (n,) epoch ids (default: one epoch)."""
        p, _ = self._forward(X, groups)
        return np.stack([1.0 - p, p], axis=1)

    def predict(self, X: NDArray, *, groups: NDArray | None = None, threshold: float = 0.5) -> NDArray[np.int8]:
        """(n,) 1 where p(NLOS) > ``threshold``."""
        return (self.predict_proba(X, groups=groups)[:, 1] > threshold).astype(np.int8)

    def predict_error_m(self, X: NDArray, *, groups: NDArray | None = None) -> NDArray[np.float64]:
        """(n,) predicted pseudorange error, m."""
        _, e = self._forward(X, groups)
        return e

    def predict_epoch(self, Z: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
        """Fast path for one receiver epoch: normalised ``Z`` (n, T, 5) -> (p, error_m).

        Runs on the path :meth:`compile_epoch_path` chose (ONNX Runtime, TorchScript or the
        eager network; the same numbers to 1e-5).
        """
        if self._ort is not None:
            return run_epoch_graph(self._ort, Z, self.error_scale_m)
        Z = np.ascontiguousarray(Z, dtype=np.float32)
        fn = self._epoch_fn if self._epoch_fn is not None else self.net_.forward_epoch
        with torch.inference_mode(), _native_rnn():
            logit, err = fn(torch.from_numpy(Z))
            p = torch.sigmoid(logit)
        return p.numpy().astype(np.float64), err.numpy().astype(np.float64) * float(self.error_scale_m)

    _epoch_fn = None
    _ort = None
    onnx_epoch_: bytes | None = None

    def export_epoch_onnx(self) -> bytes | None:
        """:meth:`forward_epoch` as an ONNX graph (any number of satellites), or None when
        the exporter is unavailable (it needs the ``onnx`` package)."""
        import io
        import warnings

        self._check_fitted()
        buf = io.BytesIO()
        x = torch.zeros(20, int(self.n_steps_), N_FEATURES)
        try:
            with warnings.catch_warnings(), _native_rnn(), torch.no_grad():
                warnings.simplefilter("ignore")  # exporter notes on shape arithmetic: checked at load
                torch.onnx.export(_EpochForward(self.net_).eval(), (x,), buf, input_names=["x"],
                                  output_names=["logit", "err"],
                                  dynamic_axes={"x": {0: "n"}, "logit": {0: "n"}, "err": {0: "n"}}, opset_version=17,
                                  dynamo=False)
        except Exception as err:  # noqa: BLE001 - any exporter failure leaves the torch path
            logger.info("%s: no ONNX export (%s: %s)", self.kind, type(err).__name__, err)
            return None
        return buf.getvalue()

    def _matches_eager(self, fn: Callable[[NDArray], tuple[NDArray, NDArray]]) -> bool:
        # inputs a stored graph cannot anticipate (fresh entropy on every check)
        gen = torch.Generator().manual_seed(int(np.random.SeedSequence().entropy % 2**63))
        with torch.inference_mode(), _native_rnn():
            for n in (1, 3, 29):
                z = torch.randn(n, int(self.n_steps_), N_FEATURES, generator=gen)
                ref = self.net_.forward_epoch(z)
                got = fn(z.numpy())
                if not all(np.allclose(np.asarray(g), r.numpy(), atol=1e-5) for g, r in zip(got, ref)):
                    return False
        return True

    def compile_epoch_path(self) -> str:
        """Choose the fastest per-epoch inference path that reproduces the eager network.

        1. ONNX Runtime (one thread) on the graph stored in the model file if it has the
           exporter's structure and this network's weights (:func:`stored_graph_problem`),
           else on a graph exported now:
           the LSTMs and the attention as native kernels, ~2-3x faster than torch for one
           epoch of ~20 sequences of 5 steps.
        2. A TorchScript trace of :meth:`forward_epoch` (Python overhead removed).
        3. The eager network.

        Each candidate is kept only if it reproduces the eager network on epochs of 1, 3 and
        29 satellites (atol 1e-5). Returns ``"onnxruntime"``, ``"torchscript"`` or ``"eager"``.
        """
        self._check_fitted()
        self._ort, self._epoch_fn = None, None
        try:
            import onnxruntime as ort
        except ImportError:  # pragma: no cover - onnxruntime is a dependency
            ort = None
        if ort is not None:
            # the graph from the model file first; if it is missing or does not reproduce the
            # network (another exporter or runtime version), a fresh export of these weights
            for source in ("model file", "export"):
                blob = self.onnx_epoch_ if source == "model file" else self.export_epoch_onnx()
                if blob is None:
                    continue
                if source == "model file":
                    weights = [v.detach().cpu().numpy() for v in self.net_.state_dict().values()]
                    problem = stored_graph_problem(blob, weights)
                    if problem is not None:  # never run a graph that is not the exporter's
                        logger.warning("%s: ONNX graph in the model file refused (%s); exporting from the weights",
                                       self.kind, problem)
                        continue
                sess = self._onnx_session(ort, blob)
                if sess is not None:
                    self._ort, self.onnx_epoch_ = sess, blob
                    return "onnxruntime"
            logger.warning("%s: no ONNX graph reproduces the network; using torch", self.kind)
        return "torchscript" if self.trace_epoch_path() else "eager"

    def _onnx_session(self, ort, blob: bytes):
        """An ONNX Runtime session (one thread) of ``blob`` if it reproduces the eager network, else None."""
        try:
            sess = onnx_session(blob)
            return sess if self._matches_eager(lambda z: sess.run(None, {"x": z})) else None
        except Exception as err:  # noqa: BLE001 - a graph ORT cannot run leaves the torch path
            logger.info("%s: ONNX Runtime cannot run the graph (%s)", self.kind, err)
            return None

    def trace_epoch_path(self) -> bool:
        """Trace :meth:`forward_epoch` with TorchScript (saves ~30 % of the eager per-epoch
        time, Python overhead); kept only if it reproduces the eager network (see
        :meth:`compile_epoch_path`). Returns whether the traced path is in use."""
        import warnings

        self._check_fitted()
        self._epoch_fn = None
        try:
            with warnings.catch_warnings(), _native_rnn(), torch.no_grad():
                warnings.simplefilter("ignore")  # tracer notes about shape arithmetic: checked below
                traced = torch.jit.trace_module(self.net_, {"forward_epoch": (torch.zeros(20, int(self.n_steps_),
                                                                                          N_FEATURES),)})
            ok = self._matches_eager(lambda z: tuple(t.numpy() for t in traced.forward_epoch(torch.from_numpy(z))))
        except (RuntimeError, torch.jit.Error) as err:  # pragma: no cover - depends on the torch build
            logger.warning("%s: keeping the eager network for per-epoch inference (%s)", self.kind, err)
            return False
        if ok:
            self._epoch_fn = traced.forward_epoch
        return ok

    # -- persistence -----------------------------------------------------------------------
    def to_arrays(self) -> dict[str, NDArray]:
        self._check_fitted()
        out = {f"net.{k}": v.detach().cpu().numpy() for k, v in self.net_.state_dict().items()}
        out.update(self.scaler_.to_arrays())
        out["n_steps"] = np.array(self.n_steps_)
        blob = self.onnx_epoch_ or self.export_epoch_onnx()  # fit() clears a graph of older weights
        if blob is not None:  # the per-epoch inference graph, so loading a gate need not export it
            out["onnx_epoch"] = np.frombuffer(blob, dtype=np.uint8)
        return out

    def learned_meta(self) -> dict:
        return {"best_epoch": int(getattr(self, "best_epoch_", -1)), "history": getattr(self, "history_", {})}

    def restore_learned_meta(self, learned: dict) -> None:
        """Inverse of :meth:`learned_meta` (a loaded model keeps its training record)."""
        self.best_epoch_ = int(learned.get("best_epoch", -1))
        self.history_ = dict(learned.get("history", {}))

    @classmethod
    def from_arrays(cls, params: dict, arrays: dict) -> "NetEstimator":
        est = cls(**params)
        est.scaler_ = FeatureScaler.from_arrays(arrays)
        est.n_steps_ = int(arrays["n_steps"])
        est.net_ = est._build()
        state = {k[4:]: torch.from_numpy(np.array(v)) for k, v in arrays.items() if k.startswith("net.")}
        try:
            est.net_.load_state_dict(state)
        except RuntimeError as err:
            raise InputError(f"model weights do not fit the {cls.kind} network: {str(err).splitlines()[0]}") from None
        est.net_.eval()
        if "onnx_epoch" in arrays:
            est.onnx_epoch_ = np.asarray(arrays["onnx_epoch"], dtype=np.uint8).tobytes()
        return est


class AttnLstmClassifier(NetEstimator):
    """The paper's attention-enhanced LSTM (``attn_lstm``); see :class:`NetEstimator` for the
    training parameters. ``n_heads``: attention heads; ``attention``/``bilstm``: the ablation
    switches."""

    kind = "attn_lstm"

    def __init__(self, *, hidden_size: int = 32, n_heads: int = 4, mlp_hidden: int = 64, attention: bool = True,
                 bilstm: bool = True, epochs: int = 30, batch_size: int = 32, lr: float = 2e-3,
                 milestones: tuple[float, ...] = (0.6, 0.85), gamma: float = 0.1, weight_decay: float = 0.0,
                 error_weight: float = 0.2, error_scale_m: float = 10.0, azimuth_augment: bool = True,
                 seed: int = 0, n_threads: int = 2):
        super().__init__(hidden_size=hidden_size, mlp_hidden=mlp_hidden, epochs=epochs, batch_size=batch_size, lr=lr,
                         milestones=milestones, gamma=gamma, weight_decay=weight_decay, error_weight=error_weight,
                         error_scale_m=error_scale_m, azimuth_augment=azimuth_augment, seed=seed,
                         n_threads=n_threads)
        self.n_heads = n_heads
        self.attention = attention
        self.bilstm = bilstm

    def _build(self) -> nn.Module:
        return AttnLstmNet(N_FEATURES, int(self.hidden_size), int(self.n_heads), int(self.mlp_hidden),
                           bool(self.attention), bool(self.bilstm))


class LstmClassifier(NetEstimator):
    """The LSTM baseline (``lstm``); see :class:`NetEstimator` for the parameters."""

    kind = "lstm"

    def _build(self) -> nn.Module:
        return LstmNet(N_FEATURES, int(self.hidden_size), int(self.mlp_hidden))


# --------------------------------------------------------------------------- batching

def _weighted_mean(v: torch.Tensor, w: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """mean(w·v) with weights of mean 1 over the training rows (:meth:`_Packed.build`): an
    observation of weight 2 counts twice across batches, not only within its own batch; a zero
    that keeps the graph when the batch has no such rows."""
    return (w * v).mean() if v.numel() else like.sum() * 0.0


class _Batch:
    __slots__ = ("x", "g", "s", "y", "e", "w", "n_groups", "n_slots")

    def __init__(self, x, g, s, y, e, w, n_groups, n_slots):
        self.x, self.g, self.s, self.y, self.e, self.w = x, g, s, y, e, w
        self.n_groups, self.n_slots = n_groups, n_slots


class _Packed:
    """Training rows sorted by epoch, so a batch of epochs is a few contiguous slices."""

    def __init__(self, x, y, e, w, g, s, starts, counts):
        self.x, self.y, self.e, self.w, self.g, self.s = x, y, e, w, g, s
        self.starts, self.counts = starts, counts
        self.n_groups = int(starts.size)

    @staticmethod
    def build(Z: NDArray, y: NDArray, groups: NDArray, error_m: NDArray | None, scale_m: float,
              weight: NDArray | None = None) -> "_Packed":
        g, s, _, _ = pack_groups(np.asarray(groups))
        order = np.lexsort((s, g))
        counts = np.bincount(g, minlength=int(g.max()) + 1 if g.size else 0)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        e = np.full(len(y), np.nan) if error_m is None else np.asarray(error_m, np.float64) / scale_m
        w = None
        if weight is not None:  # finite, >= 0, not all zero (gate.train.row_weights)
            weight = np.asarray(weight, np.float64)
            w = torch.from_numpy((weight / weight.mean()).astype(np.float32)[order])
        return _Packed(torch.from_numpy(np.ascontiguousarray(Z[order])),
                       torch.from_numpy(np.asarray(y, np.float32)[order]),
                       torch.from_numpy(e[order].astype(np.float32)), w,
                       g[order], s[order], starts, counts)

    def batch(self, groups: NDArray) -> _Batch:
        counts = self.counts[groups]
        rows = np.repeat(self.starts[groups] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + \
            np.arange(int(counts.sum()))
        rows_t = torch.from_numpy(rows)
        g_local = np.repeat(np.arange(groups.size), counts)
        return _Batch(self.x[rows_t], torch.from_numpy(g_local), torch.from_numpy(self.s[rows]), self.y[rows_t],
                      self.e[rows_t], None if self.w is None else self.w[rows_t], int(groups.size),
                      int(counts.max()) if counts.size else 0)

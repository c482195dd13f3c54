"""Compact torch classifiers: a GRU on embedding sequences and a CNN on log-mel frames (CPU).

- :class:`EmbeddingGRU`: a GRU over ``(T, 128)`` VGGish-style frame embeddings (the seed's
  model, smaller); the last hidden state of the top layer, with ``log T``, feeds the heads. An
  auxiliary head learns the CCM scenario (pour on the table, pour held, shake) during training
  where it is known (file names and annotations give it); it is not used to predict.
- :class:`MelCNN`: four conv blocks over ``(T, n_mels)`` log-mel frames of the raw audio; the
  masked mean and max over time, the last state of a GRU over the conv features (a CRNN: how
  the sound ends against how it starts) and ``log duration`` feed the heads (~0.05 M parameters).

Both take ``targets``: ``"multitask"`` (one trunk, a type head and a level head, summed losses),
``"joint"`` (one 7-class head, marginalised; type none <=> level empty by construction) or
``"separate"`` (two nets). Training is deterministic for a seed on CPU (fixed torch and numpy
seeds, single-process data), and ``seeds`` with several values bags nets whose probabilities
are averaged.

Files (``.safetensors``, see :mod:`audio.modelfile`): every net's weights and the input
normalisation as raw tensors, the config and label maps as a JSON header; nothing is unpickled.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from .classifiers import FillingPrediction, check_embedding, joint_labels, joint_to_type_level
from .features import MelConfig, audio_log_mel
from .io import Audio
from .labels import JOINT_CLASSES, LEVEL_NAMES, TYPE_NAMES, label_maps
from .modelfile import FORMAT, FORMAT_VERSION, ModelFileError, read_safetensors, write_safetensors

__all__ = ["GRUConfig", "CNNConfig", "EmbeddingGRU", "MelCNN", "load_net", "count_parameters"]


@dataclass(frozen=True)
class GRUConfig:
    """GRU on (T, 128) embedding sequences."""

    hidden: int = 128
    """Hidden units per layer."""
    layers: int = 2
    """Stacked GRU layers."""
    dropout: float = 0.2
    """Between layers and before the heads."""
    epochs: int = 50
    """Passes over the training set."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch: int = 64
    """Sequences per batch (padded, packed)."""
    targets: Literal["multitask", "joint", "separate"] = "multitask"
    """Heads: type + level on one trunk, one 7-class head, or two nets."""
    scenario_head: bool = True
    """Train an auxiliary head on the CCM scenario (0-2) where it is known; unused at prediction."""
    seeds: tuple[int, ...] = (0,)
    """One net per seed; their probabilities are averaged."""
    input_dim: int = 128
    """Values per embedding frame."""
    threads: int = 2
    """torch CPU threads."""


@dataclass(frozen=True)
class CNNConfig:
    """Compact CNN on log-mel frames of the mixed-down audio."""

    mel: MelConfig = MelConfig()
    """Log-mel frames."""
    channels: tuple[int, ...] = (8, 16, 32, 32)
    """Output channels of the conv blocks (3x3 conv, batch norm, ReLU, 2x2 max pool)."""
    dropout: float = 0.3
    """Before the heads."""
    epochs: int = 20
    """Passes over the training set."""
    lr: float = 2e-3
    """AdamW learning rate (cosine decay)."""
    weight_decay: float = 1e-3
    """AdamW weight decay."""
    batch: int = 16
    """Clips per batch (padded in time, masked)."""
    max_frames: int = 640
    """Longest input in frames (20.5 s at the default hop); longer clips are cut to their middle."""
    rnn: int = 64
    """Hidden units of a GRU over the conv features in time (a CRNN); 0: pooling only (a CNN)."""
    freq_pools: int = 2
    """Conv blocks that also halve the frequency axis (the others pool time only)."""
    freq_shift: int = 4
    """Training augmentation: shift each clip's mel bands by a random -k..k (0: none). One band
    is ~11 % in frequency near 1 kHz: +-4 bands mimic containers +-50 % taller or shorter,
    whose air-column resonances lie at scaled frequencies."""
    targets: Literal["multitask", "joint", "separate"] = "multitask"
    """Heads: type + level on one trunk, one 7-class head, or two nets."""
    seeds: tuple[int, ...] = (0,)
    """One net per seed; their probabilities are averaged."""
    threads: int = 2
    """torch CPU threads."""


def count_parameters(module) -> int:
    """Trainable parameters of a torch module."""
    return int(sum(p.numel() for p in module.parameters() if p.requires_grad))


def _heads_for(targets: str) -> list[list[int]]:
    """Head sizes of each net: multitask one net [4, 3]; joint one net [7]; separate [4] and [3]."""
    if targets == "multitask":
        return [[len(TYPE_NAMES), len(LEVEL_NAMES)]]
    if targets == "joint":
        return [[len(JOINT_CLASSES)]]
    return [[len(TYPE_NAMES)], [len(LEVEL_NAMES)]]


def _torch_modules():
    import torch
    from torch import nn

    class GRUNet(nn.Module):
        def __init__(self, input_dim: int, hidden: int, layers: int, dropout: float, heads: list[int]):
            super().__init__()
            self.gru = nn.GRU(input_dim, hidden, layers, batch_first=True, dropout=dropout if layers > 1 else 0.0)
            self.drop = nn.Dropout(dropout)
            self.heads = nn.ModuleList([nn.Linear(hidden + 1, n) for n in heads])

        def forward(self, x, lengths):
            packed = nn.utils.rnn.pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
            _, h = self.gru(packed)
            z = self.drop(torch.cat([h[-1], torch.log(lengths.float())[:, None]], dim=1))
            return [head(z) for head in self.heads]

    class CNNNet(nn.Module):
        """Conv blocks pool time and frequency; the frequency axis left is flattened into
        features, so where a resonance sits (its pitch) survives for the GRU over time."""

        def __init__(self, n_mels: int, channels: Sequence[int], dropout: float, heads: list[int],
                     rnn: int = 0, freq_pools: int = 2):
            super().__init__()
            blocks, c_in = [], 1
            for k, c in enumerate(channels):
                pool = (2, 2) if k < freq_pools else (2, 1)
                blocks += [nn.Conv2d(c_in, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(),
                           nn.MaxPool2d(pool)]
                c_in = c
            self.body = nn.Sequential(*blocks)
            self.down = 2 ** len(channels)
            n_freq = n_mels // 2 ** min(freq_pools, len(channels))
            width = max(rnn, 32)
            self.proj = nn.Sequential(nn.Linear(c_in * n_freq, width), nn.ReLU())
            self.drop = nn.Dropout(dropout)
            self.rnn = nn.GRU(width, rnn, batch_first=True) if rnn else None
            self.heads = nn.ModuleList([nn.Linear(2 * width + rnn + 1, n) for n in heads])

        def forward(self, x, lengths):
            # x: (B, T, n_mels); lengths: frames of each clip before padding
            z = self.body(x[:, None])  # (B, C, T', F')
            b, c, t_out, f = z.shape
            z = self.proj(z.permute(0, 2, 1, 3).reshape(b, t_out, c * f))  # (B, T', width)
            steps = torch.clamp(lengths // self.down, min=1, max=t_out)
            valid = (torch.arange(t_out)[None, :] < steps[:, None])[:, :, None]
            mean = (z * valid).sum(1) / valid.sum(1)
            mx = torch.where(valid, z, torch.full_like(z, -1e9)).amax(1)
            parts = [mean, mx]
            if self.rnn is not None:  # order in time: how the sound ends against how it starts
                packed = nn.utils.rnn.pack_padded_sequence(z, steps.cpu(), batch_first=True, enforce_sorted=False)
                parts.append(self.rnn(packed)[1][-1])
            feats = torch.cat(parts + [torch.log(lengths.float())[:, None] - 6.0], dim=1)
            return [head(self.drop(feats)) for head in self.heads]

    return torch, nn, GRUNet, CNNNet


def _pad(seqs: Sequence[np.ndarray], *, multiple: int = 1):
    import torch

    lengths = np.array([len(s) for s in seqs])
    t_max = int(lengths.max())
    t_max = int(np.ceil(t_max / multiple) * multiple)
    out = np.zeros((len(seqs), t_max, seqs[0].shape[1]), dtype=np.float32)
    for i, s in enumerate(seqs):
        out[i, : len(s)] = s
    return torch.from_numpy(out), torch.from_numpy(lengths)


class _NetClassifier:
    """Shared training, prediction and files of the two nets."""

    kind = ""
    config: GRUConfig | CNNConfig
    FILE_SUFFIX = ".safetensors"

    def __init__(self, config, *, name: str | None = None):
        self.config = config
        self.name = name or self.default_name
        self.nets_: list[list] = []  # per seed: one module per head group
        self.norm_: tuple[np.ndarray, np.ndarray] | None = None

    # subclasses: _build(heads) -> module; _prepare(features) -> list of (T, d) arrays
    def _normalise(self, seqs: list[np.ndarray]) -> list[np.ndarray]:
        if self.norm_ is None:
            return seqs
        mu, sd = self.norm_
        return [((s - mu) / sd).astype(np.float32) for s in seqs]

    def _head_groups(self) -> list[list[int]]:
        """Head sizes of each net, the auxiliary scenario head last in the first net."""
        heads = _heads_for(self.config.targets)
        if getattr(self.config, "scenario_head", False):
            heads[0] = heads[0] + [3]
        return heads

    def fit_features(self, features, filling_type, filling_level, groups=None, *, scenario=None):
        """Train on features of n clips; ``scenario`` (n,) int, -1 unknown, feeds the aux head."""
        torch, nn, _, _ = _torch_modules()
        cfg = self.config
        seqs = self._prepare(features)
        self.norm_ = self._fit_norm(seqs)
        seqs = self._normalise(seqs)
        ft, fl = np.asarray(filling_type, int), np.asarray(filling_level, int)
        if cfg.targets == "joint":
            groups_y = [[joint_labels(ft, fl)]]
        elif cfg.targets == "multitask":
            groups_y = [[ft, fl]]
        else:
            groups_y = [[ft], [fl]]
        heads = self._head_groups()
        if len(heads[0]) > len(groups_y[0]):
            sc = np.full(len(ft), -1) if scenario is None else np.asarray(scenario, int)
            groups_y[0] = groups_y[0] + [np.where((sc >= 0) & (sc <= 2), sc, -1)]
        prev_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        try:
            self.nets_ = []
            for seed in cfg.seeds:
                nets = []
                for g, (hsizes, ys) in enumerate(zip(heads, groups_y)):
                    torch.manual_seed(seed * 1000 + g)
                    net = self._build(hsizes)
                    self._train(net, seqs, [torch.from_numpy(y) for y in ys],
                                np.random.default_rng([seed, g]))
                    net.eval()
                    nets.append(net)
                self.nets_.append(nets)
        finally:
            torch.set_num_threads(prev_threads)
        return self

    def _fit_norm(self, seqs):
        return None

    def _optimizer(self, net):
        import torch

        return torch.optim.Adam(net.parameters(), lr=self.config.lr), None

    def _train(self, net, seqs, ys, rng: np.random.Generator) -> None:
        torch, nn, _, _ = _torch_modules()
        cfg = self.config
        opt, sched = self._optimizer(net)
        n = len(seqs)
        for _ in range(cfg.epochs):
            net.train()
            order = rng.permutation(n)
            for b in range(0, n, cfg.batch):
                idx = order[b : b + cfg.batch]
                if len(idx) < 2 and n >= 2:  # batch norm needs two samples
                    continue
                x, lengths = _pad([seqs[i] for i in idx], multiple=self._pad_multiple)
                x = self._augment(x, rng)
                outs = net(x, lengths)
                # -1 marks an unknown target (the scenario of an unlabelled clip): no loss
                loss = sum(nn.functional.cross_entropy(o, y[idx], ignore_index=-1)
                           for o, y in zip(outs, ys) if bool((y[idx] >= 0).any()))
                opt.zero_grad()
                loss.backward()
                opt.step()
            if sched is not None:
                sched.step()

    _pad_multiple = 1

    def _augment(self, x, rng: np.random.Generator):
        """A training batch, augmented (the default: as it is)."""
        return x

    def predict_features(self, features) -> FillingPrediction:
        torch, _, _, _ = _torch_modules()
        if not self.nets_:
            raise RuntimeError(f"{self.name}: not fitted")
        seqs = self._normalise(self._prepare(features))
        cfg = self.config
        prev_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        preds = []
        try:
            with torch.no_grad():
                for nets in self.nets_:
                    outs = []
                    for b in range(0, len(seqs), 64):
                        x, lengths = _pad(seqs[b : b + 64], multiple=self._pad_multiple)
                        outs.append([torch.softmax(o, dim=1).numpy()
                                     for net, hs in zip(nets, _heads_for(cfg.targets))
                                     for o in net(x, lengths)[: len(hs)]])  # aux head dropped
                    probs = [np.concatenate([o[k] for o in outs]) for k in range(len(outs[0]))]
                    preds.append(probs)
        finally:
            torch.set_num_threads(prev_threads)
        mean = [np.mean([p[k] for p in preds], axis=0) for k in range(len(preds[0]))]
        if cfg.targets == "joint":
            return joint_to_type_level(mean[0])
        return FillingPrediction(mean[0], mean[1])

    def fit(self, items, filling_type, filling_level, groups=None, *, sources=None, scenario=None):
        return self.fit_features(self.featurize(items, sources=sources), filling_type, filling_level, groups,
                                 scenario=scenario)

    def predict(self, items, *, sources=None) -> FillingPrediction:
        return self.predict_features(self.featurize(items, sources=sources))

    def parameters_count(self) -> int:
        """Trainable parameters of one seed's nets."""
        return sum(count_parameters(n) for n in self.nets_[0]) if self.nets_ else 0

    def save(self, path: str | Path) -> Path:
        """Write one safetensors file: config, label maps, normalisation and every net's weights.

        Tensors are named ``net.<seed index>.<head group>.<state dict key>`` and ``norm.mean``,
        ``norm.std``; the header's ``nets`` gives the head groups per seed.
        """
        if not self.nets_:
            raise RuntimeError(f"{self.name}: not fitted")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "kind": self.kind, "name": self.name,
            "config": _jsonable(dataclasses.asdict(self.config)), "labels": label_maps(),
            "nets": [len(nets) for nets in self.nets_], "norm": self.norm_ is not None,
        }
        arrays = {f"net.{i}.{g}.{k}": v.detach().cpu().numpy()
                  for i, nets in enumerate(self.nets_) for g, net in enumerate(nets)
                  for k, v in net.state_dict().items()}
        if self.norm_ is not None:
            arrays["norm.mean"], arrays["norm.std"] = (np.asarray(a, np.float32) for a in self.norm_)
        return write_safetensors(path, header, arrays)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


class EmbeddingGRU(_NetClassifier):
    """GRU on ``(T, 128)`` embedding sequences (see module docs). T = 1 works; T = 0 is refused."""

    kind = "gru"
    input: Literal["embedding"] = "embedding"

    def __init__(self, config: GRUConfig = GRUConfig(), *, name: str | None = None):
        super().__init__(config, name=name)

    @property
    def default_name(self) -> str:
        return f"gru-{self.config.targets}"

    def featurize(self, items: Sequence, *, sources: Sequence[str] | None = None) -> list[np.ndarray]:
        """Checked float32 ``(T, d)`` sequences (:class:`EmbeddingError` names an empty one)."""
        sources = list(sources) if sources is not None else [None] * len(items)
        return [check_embedding(e, dim=self.config.input_dim, source=s) for e, s in zip(items, sources)]

    def _prepare(self, features):
        return [check_embedding(e, dim=self.config.input_dim) for e in features]

    def _build(self, heads):
        _, _, GRUNet, _ = _torch_modules()
        c = self.config
        return GRUNet(c.input_dim, c.hidden, c.layers, c.dropout, heads)


class MelCNN(_NetClassifier):
    """Compact CNN on log-mel frames of the raw (mixed-down) audio (see module docs)."""

    kind = "cnn"
    input: Literal["audio"] = "audio"
    _pad_multiple = 16

    def __init__(self, config: CNNConfig = CNNConfig(), *, name: str | None = None):
        super().__init__(config, name=name)
        self._pad_multiple = 2 ** len(config.channels)

    @property
    def default_name(self) -> str:
        return f"cnn-{self.config.targets}"

    def featurize(self, items: Sequence, *, sources: Sequence[str] | None = None) -> list[np.ndarray]:
        """``(T, n_mels)`` log-mel frames of each clip (:class:`FeatureError` names a bad one)."""
        sources = list(sources) if sources is not None else [None] * len(items)
        out = []
        for item, src in zip(items, sources):
            if not isinstance(item, Audio):
                raise TypeError(f"{src or 'item'}: expected an Audio clip, got {type(item).__name__}")
            out.append(audio_log_mel(item, config=self.config.mel, source=src))
        return out

    def _prepare(self, features):
        m = self.config.max_frames
        out = []
        for f in features:
            f = np.asarray(f, np.float32)
            if len(f) > m:
                start = (len(f) - m) // 2
                f = f[start : start + m]
            out.append(f)
        return out

    def _augment(self, x, rng: np.random.Generator):
        """Shift each training clip's mel bands by a random -k..k (edge bands repeated)."""
        k = self.config.freq_shift
        if k <= 0:
            return x
        import torch

        shifts = rng.integers(-k, k + 1, size=len(x))
        n = x.shape[2]
        idx = np.clip(np.arange(n)[None, :] - shifts[:, None], 0, n - 1)
        return torch.gather(x, 2, torch.from_numpy(idx)[:, None, :].expand(-1, x.shape[1], -1))

    def _fit_norm(self, seqs):
        allf = np.concatenate(seqs)
        return allf.mean(axis=0).astype(np.float32), (allf.std(axis=0) + 1e-3).astype(np.float32)

    def _optimizer(self, net):
        import torch

        c = self.config
        opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        return opt, torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(c.epochs, 1))

    def _build(self, heads):
        _, _, _, CNNNet = _torch_modules()
        c = self.config
        return CNNNet(c.mel.n_mels, c.channels, c.dropout, heads, c.rnn, c.freq_pools)


def load_net(path: str | Path) -> EmbeddingGRU | MelCNN:
    """Read a safetensors file written by :meth:`EmbeddingGRU.save` or :meth:`MelCNN.save`.

    Raises
    ------
    ModelFileError
        If it is not a safetensors file, not a fillmass net of this format version, or its
        weights do not fit the nets its config builds.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "model file not found")
    header, arrays = read_safetensors(path)
    kind = header.get("kind")
    try:
        cfg = dict(header["config"])
        if kind == "gru":
            cfg["seeds"] = tuple(cfg["seeds"])
            model = EmbeddingGRU(GRUConfig(**cfg), name=header["name"])
        elif kind == "cnn":
            cfg["seeds"], cfg["channels"] = tuple(cfg["seeds"]), tuple(cfg["channels"])
            cfg["mel"] = MelConfig(**cfg["mel"])
            model = MelCNN(CNNConfig(**cfg), name=header["name"])
        else:
            raise ModelFileError(path, f"holds a {kind!r} model, not a net")
        heads = model._head_groups()
        if len(header["nets"]) != len(model.config.seeds):
            raise ValueError(f"{len(header['nets'])} seeds of nets, the config has {len(model.config.seeds)}")
        model.nets_ = []
        used = set()
        for i, n_groups in enumerate(header["nets"]):
            if n_groups != len(heads):
                raise ValueError(f"seed {i} has {n_groups} nets, the config builds {len(heads)}")
            nets = []
            for g, hsizes in enumerate(heads):
                net = model._build(hsizes)
                prefix = f"net.{i}.{g}."
                state = {k[len(prefix):]: torch.from_numpy(np.array(v))
                         for k, v in arrays.items() if k.startswith(prefix)}
                used.update(prefix + k for k in state)
                net.load_state_dict(state, strict=True)
                net.eval()
                nets.append(net)
            model.nets_.append(nets)
        if header["norm"]:
            model.norm_ = (arrays["norm.mean"], arrays["norm.std"])
            used.update(("norm.mean", "norm.std"))
        extra = sorted(set(arrays) - used)
        if extra:
            raise ValueError(f"tensors no net reads: {extra[:5]}")
    except ModelFileError:
        raise
    except Exception as e:  # missing keys, shape mismatches
        raise ModelFileError(path, f"inconsistent model file ({type(e).__name__}: {e})") from e
    return model

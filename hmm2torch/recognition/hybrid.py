"""Hybrid HMM2 / network recognisers: decoding runs through a compiled network whose emission is
a network (each run sees its true length), the grammar without self-edges that one-state models
need, and the recogniser as plain data (``save_hybrid`` / ``load_hybrid``: the safe checkpoint of
:mod:`hmm2torch.checkpoint`, plain tensors and data, written atomically). The hybrid
experiments that train and score them are :mod:`hmm2torch.experiments.hybrid`."""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from ..checkpoint import CheckpointError, check_state_dict, check_triples, load_checkpoint, save_checkpoint, spec_count
from ..training.hybrid import HybridModels, Seg
from .decode import recognize, recognize_marginal

__all__ = ["DECODERS", "decode_runs", "drop_self_edges", "frame_segments", "save_hybrid", "load_hybrid"]


def frame_segments(labels) -> list[Seg]:
    """Per-frame labels (T,) -> segments of equal consecutive labels."""
    out, a = [], 0
    labels = list(labels)
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[a]:
            out.append(Seg(a, t, str(labels[a])))
            a = t
    return out


# frame labelling of a run: the Viterbi path, or per frame the label of largest posterior
DECODERS = ("viterbi", "posterior")


def decode_runs(net, xs: list, shared=None, batch_size: int = 16, decoder: str = "viterbi") -> list:
    """Recognise runs (list of (T, D)) through a compiled network in length-sorted batches; a
    network emission sees each run's true length (its context windows never read padding).
    ``decoder``: ``"viterbi"`` (the best path, ``decode.recognize``) or ``"posterior"`` (the
    maximum-posterior-marginal labelling, ``decode.recognize_marginal``)."""
    if decoder not in DECODERS:
        raise ValueError(f"decoder: expected one of {list(DECODERS)}, got {decoder!r}")
    run = recognize if decoder == "viterbi" else recognize_marginal
    order = np.argsort([x.shape[0] for x in xs])
    res: list = [None] * len(xs)
    dt = net.model.dtype
    for s in range(0, len(xs), batch_size):
        idx = order[s : s + batch_size]
        L = torch.tensor([xs[i].shape[0] for i in idx])
        X = torch.zeros(len(idx), int(L.max()), xs[0].shape[1], dtype=dt)
        for b, i in enumerate(idx):
            X[b, : L[b]] = xs[i]
        if hasattr(shared, "sequence_lengths"):  # a network emission: its windows stop at each run's end
            with shared.sequence_lengths(L):
                r = run(net, X, L)
        else:
            r = run(net, X, L)
        for b, i in enumerate(idx):
            res[i] = r.segments[b]
    return res


def drop_self_edges(g):
    """The grammar without node self-edges (rows renormalised with their final mass): one-state
    models cannot tell a re-entry from staying, and merged label sequences never repeat a label."""
    fol = np.array(g.follow, dtype=np.float64, copy=True)
    np.fill_diagonal(fol, 0.0)
    tot = fol.sum(1) + g.final
    safe = np.where(tot > 0, tot, 1.0)
    return g._replace(
        follow=np.where(tot[:, None] > 0, fol / safe[:, None], fol), final=np.where(tot > 0, g.final / safe, g.final)
    )


def save_hybrid(path: str | os.PathLike, hm: HybridModels, grammar, extra: dict | None = None) -> str:
    """A hybrid recogniser as a safe checkpoint (plain data, ``weights_only=True``): the shared
    emission's ``to_config()`` and state dict, every label's transition logits, the grammar."""
    st = {
        "format": "hmm2torch.hybrid/1",
        "emission": {"config": hm.shared.to_config(), "state_dict": hm.shared.state_dict()},
        "labels": list(hm.labels),
        "sizes": dict(hm.sizes),
        "topology": {
            lab: {"start_mask": m.start_mask, "trans1_mask": m.trans1_mask, "triples": m.structure.triples}
            for lab, m in hm.models.items()
        },
        "transitions": {
            lab: {k: v for k, v in m.state_dict().items() if not k.startswith("emission.")}
            for lab, m in hm.models.items()
        },
        "grammar": {
            "names": list(grammar.names),
            "initial": torch.as_tensor(grammar.initial),
            "follow": torch.as_tensor(grammar.follow),
            "final": torch.as_tensor(grammar.final),
            "positions": list(grammar.positions),
            "text": grammar.text,
        },
        "extra": json.loads(json.dumps(extra or {}, default=str)),
    }
    return save_checkpoint(st, path)  # plain data checked, stamped with its checksum, atomic


def load_hybrid(path: str | os.PathLike, network_only: bool = False):
    """(HybridModels, Grammar) from :func:`save_hybrid` (no pickled objects: weights_only; the
    checksum verified; every entry checked, a ``ValueError`` naming the file otherwise). A
    checkpoint whose ``extra`` records an ``expert_weight`` > 0 (the job decoded with the network
    times a frozen forest, which the checkpoint cannot hold) is refused unless ``network_only``:
    then the network alone is loaded, which does not decode as the job's table was measured."""
    from ..model import HMM2
    from ..neural import EmissionView, emission_from_config
    from ..topology import Topology
    from .checkpoint import grammar_from_spec

    path = str(path)
    st = load_checkpoint(path, "hybrid recogniser checkpoint")
    if not isinstance(st, dict) or st.get("format") != "hmm2torch.hybrid/1":
        raise CheckpointError(f"path: {path} is not a hybrid recogniser checkpoint")
    weight = (st.get("extra") or {}).get("expert_weight") if isinstance(st.get("extra"), dict) else None
    if weight and not network_only:
        raise CheckpointError(
            f"{path}: the recogniser was chosen as the network times a frozen forest's posteriors "
            f"(expert_weight {weight}), which the checkpoint does not hold; load_hybrid(path, "
            "network_only=True) loads the network alone, which does not decode as the job measured it"
        )
    try:
        shared = emission_from_config(st["emission"]["config"], st["emission"]["state_dict"])
        check_state_dict(st["emission"]["state_dict"], shared.state_dict(), f"{path}: emission", strict=False)
        shared.eval()
        labels, sizes = list(st["labels"]), dict(st["sizes"])
        offsets, off, models = {}, 0, {}
        for lab in labels:
            offsets[lab] = off
            t = st["topology"][lab]
            n = spec_count(sizes, lab)
            where = f"{path}: topology[{lab!r}]"
            topo = Topology.from_masks(t["start_mask"], t["trans1_mask"], None, torch.ones(n, dtype=torch.bool))
            m = HMM2(
                n,
                EmissionView(shared, off, n),
                topology=topo,
                end="exit",
                sparse=True,
                triples=check_triples(t["triples"], n, where),
            )
            sd = st["transitions"][lab]
            own = m.state_dict()
            check_state_dict(
                sd, {k: v for k, v in own.items() if not k.startswith("emission.")}, f"{path}: transitions[{lab!r}]"
            )
            m.load_state_dict({**{k: v for k, v in own.items() if k.startswith("emission.")}, **sd})
            models[lab] = m
            off += n
        grammar = grammar_from_spec(st["grammar"], f"{path}: grammar")
    except KeyError as e:
        raise CheckpointError(f"{path}: the hybrid checkpoint lacks {e.args[0]!r}") from None
    except (TypeError, RuntimeError, AttributeError, IndexError, OverflowError) as e:
        raise CheckpointError(f"{path}: malformed hybrid checkpoint ({type(e).__name__}: {e})") from None
    except ValueError as e:
        raise CheckpointError(str(e) if str(e).startswith(path) else f"{path}: {e}") from None
    return HybridModels(labels, offsets, shared, models, sizes), grammar

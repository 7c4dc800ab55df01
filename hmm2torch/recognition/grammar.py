"""A small regular-expression grammar over model names, compiled to a weighted automaton.

Syntax (whitespace separates tokens)::

    expr    := branch ('|' branch)*
    branch  := [number] factor+            # optional branch probability first: (0.7 a | 0.3 b)
    factor  := atom [('*' | '+' | '?') [number]]   # operator probability: a*0.8, b?0.4
    atom    := NAME | '(' expr ')'
    NAME    := [A-Za-z_][A-Za-z0-9_]* ([-+.][A-Za-z_][A-Za-z0-9_]*)*   # t_left+open_door_right, Move-Forward

(so ``a+b`` is one name: write ``a+ b`` or ``(a)+ b`` for the operator)

Groups and operators nest at most :data:`MAX_NESTING` deep (a deeper text is a
:class:`GrammarError` at the group or operator that goes too deep, never a ``RecursionError``).

``E*p`` continues the loop with probability ``p`` after each pass (and enters it with ``p``),
``E+p`` repeats with ``p``, ``E?p`` takes ``E`` with ``p`` (default 0.5 for all three); branches
without a probability share what the given ones leave. The expression is compiled by the
weighted Glushkov construction: every *occurrence* of a name is one node, and the automaton is
``initial (P,)`` (probability of starting in node p), ``follow (P, P)`` (edge probability p -> q)
and ``final (P,)`` (probability of ending after p), with ``follow[p].sum() + final[p] == 1``.
Edge probabilities can instead be estimated from label sequences (:func:`estimate_edges`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

__all__ = [
    "GrammarError",
    "Grammar",
    "MAX_NESTING",
    "parse_grammar",
    "sequence_grammar",
    "estimate_edges",
    "node_paths",
    "sequence_log_prob",
]

MAX_NESTING = 100
"""Deepest nesting of groups ``( )`` plus operators ``* + ?`` applied to one another."""

_TOKEN = re.compile(
    r"\s*(?:(?P<num>\d+(?:\.\d*)?(?:[eE][-+]?\d+)?|\.\d+)|(?P<name>[A-Za-z_][A-Za-z0-9_]*(?:[-+.][A-Za-z_][A-Za-z0-9_]*)*)"
    r"|(?P<op>[()|*+?]))"
)


class GrammarError(ValueError):
    """A syntax error or an unknown model in a grammar: ``position`` (0-based character
    offset into ``text``) and ``reason``."""

    def __init__(self, text: str, position: int, reason: str) -> None:
        self.text, self.position, self.reason = text, position, reason
        caret = " " * position + "^"
        super().__init__(f"grammar: {reason} at position {position}\n  {text}\n  {caret}")


class Grammar(NamedTuple):
    """A compiled grammar: nodes are occurrences of model names.

    names (P,) model name of each node; initial (P,), final (P,) float64; follow (P, P) float64;
    positions (P,) character offset of each node in ``text``.
    """

    names: tuple[str, ...]
    initial: np.ndarray
    follow: np.ndarray
    final: np.ndarray
    positions: tuple[int, ...]
    text: str

    @property
    def n_nodes(self) -> int:
        return len(self.names)

    @property
    def models(self) -> list[str]:
        """The distinct model names, in order of first occurrence."""
        return list(dict.fromkeys(self.names))

    def edges(self) -> list[tuple[str, str, float]]:
        """Readable edges ``(from, to, probability)``; '<s>' / '</s>' for start and end."""
        out = [("<s>", f"{self.names[q]}#{q}", float(self.initial[q])) for q in np.flatnonzero(self.initial)]
        for p, q in zip(*np.nonzero(self.follow)):
            out.append((f"{self.names[p]}#{p}", f"{self.names[q]}#{q}", float(self.follow[p, q])))
        out += [(f"{self.names[p]}#{p}", "</s>", float(self.final[p])) for p in np.flatnonzero(self.final)]
        return out


# ----------------------------------------------------------------------------------- parsing
@dataclass
class _Tok:
    kind: str  # 'num' | 'name' | op char | 'end'
    text: str
    pos: int


def _tokenize(text: str) -> list[_Tok]:
    toks, i = [], 0
    while True:
        while i < len(text) and text[i].isspace():
            i += 1
        if i >= len(text):
            break
        m = _TOKEN.match(text, i)
        if m is None or m.end() == i:
            raise GrammarError(text, i, f"unexpected character {text[i]!r}")
        start = m.start(m.lastgroup)
        kind = m.lastgroup if m.lastgroup != "op" else m.group("op")
        toks.append(_Tok(kind, m.group(m.lastgroup), start))
        i = m.end()
    toks.append(_Tok("end", "", len(text)))
    return toks


# AST nodes: ('sym', name, pos) | ('seq', [items]) | ('alt', [(weight|None, item, pos)]) |
#            ('star'|'plus'|'opt', item, prob, pos)
class _Parser:
    def __init__(self, text: str) -> None:
        self.text = text
        self.toks = _tokenize(text)
        self.i = 0
        self.depth = 0  # open groups and stacked operators around the current position

    def peek(self) -> _Tok:
        return self.toks[self.i]

    def take(self) -> _Tok:
        t = self.toks[self.i]
        self.i += 1
        return t

    def error(self, tok: _Tok, reason: str) -> GrammarError:
        return GrammarError(self.text, tok.pos, reason)

    def prob(self, tok: _Tok, what: str) -> float:
        v = float(tok.text)
        if not 0.0 <= v <= 1.0:
            raise self.error(tok, f"{what} {tok.text} is not a probability in [0, 1]")
        return v

    def parse(self):
        if self.peek().kind == "end":
            raise self.error(self.peek(), "empty grammar")
        e = self.expr()
        t = self.peek()
        if t.kind == ")":
            raise self.error(t, "unbalanced ')'")
        if t.kind != "end":
            raise self.error(t, f"unexpected {t.text!r}")
        return e

    def expr(self):
        branches = [self.branch()]
        while self.peek().kind == "|":
            self.take()
            branches.append(self.branch())
        if len(branches) == 1 and branches[0][0] is None:
            return branches[0][1]
        given = [w for w, _, _ in branches if w is not None]
        if sum(given) > 1 + 1e-9:
            raise GrammarError(self.text, branches[0][2], f"branch probabilities sum to {sum(given):.6g} > 1")
        if len(given) == len(branches) and abs(sum(given) - 1) > 1e-6:
            raise GrammarError(self.text, branches[0][2], f"branch probabilities sum to {sum(given):.6g}, not 1")
        return ("alt", branches)

    def branch(self):
        t = self.peek()
        weight = None
        if t.kind == "num":
            weight = self.prob(self.take(), "branch probability")
        items = []
        while self.peek().kind in ("name", "("):
            items.append(self.factor())
        if not items:
            bad = self.peek()
            reason = {
                "|": "empty alternative",
                ")": "empty alternative or group",
                "end": "expected a model name or '('",
                "num": "a probability must come first in a branch or right after '*', '+', '?'",
                "*": "'*' with nothing before it",
                "+": "'+' with nothing before it",
                "?": "'?' with nothing before it",
            }
            raise self.error(bad, reason.get(bad.kind, f"unexpected {bad.text!r}"))
        return weight, items[0] if len(items) == 1 else ("seq", items), t.pos

    def deeper(self, tok: _Tok) -> None:
        self.depth += 1
        if self.depth > MAX_NESTING:
            raise self.error(tok, f"groups and operators nested deeper than {MAX_NESTING}")

    def factor(self):
        start = self.peek()
        item = self.atom()
        entered = self.depth
        while self.peek().kind in ("*", "+", "?"):
            op = self.take()
            self.deeper(op)
            p = 0.5
            if self.peek().kind == "num":
                p = self.prob(self.take(), f"probability of '{op.kind}'")
                if op.kind in ("*", "+") and p >= 1.0:
                    raise self.error(op, f"a loop that never ends ('{op.kind}' with probability 1)")
            if op.kind in ("*", "+") and _nullable(item):
                raise self.error(start, f"the body of '{op.kind}' can be empty")
            item = ({"*": "star", "+": "plus", "?": "opt"}[op.kind], item, p, op.pos)
        self.depth = entered
        return item

    def atom(self):
        t = self.take()
        if t.kind == "name":
            return ("sym", t.text, t.pos)
        if t.kind == "(":
            if self.peek().kind == ")":
                raise self.error(self.peek(), "empty group '()'")
            self.deeper(t)
            e = self.expr()
            self.depth -= 1
            close = self.take()
            if close.kind != ")":
                raise GrammarError(self.text, t.pos, "unbalanced '(' (no matching ')')")
            return e
        if t.kind == ")":
            raise self.error(t, "unbalanced ')'")
        if t.kind in ("*", "+", "?"):
            raise self.error(t, f"'{t.kind}' with nothing before it")
        raise self.error(t, f"unexpected {t.text or 'end of grammar'!r}")


def _nullable(node) -> bool:
    kind = node[0]
    if kind == "sym":
        return False
    if kind == "seq":
        return all(_nullable(x) for x in node[1])
    if kind == "alt":
        return any(_nullable(x) for _, x, _ in node[1])
    return kind in ("star", "opt") or _nullable(node[1])


# ------------------------------------------------------------------------ weighted Glushkov
def _glushkov(node, names: list, positions: list, follow: dict):
    """Returns (nullable weight, first {pos: w}, last {pos: w}); fills names/follow."""
    kind = node[0]
    if kind == "sym":
        p = len(names)
        names.append(node[1])
        positions.append(node[2])
        return 0.0, {p: 1.0}, {p: 1.0}
    if kind == "seq":
        n, first, last = _glushkov(node[1][0], names, positions, follow)
        for item in node[1][1:]:
            n2, f2, l2 = _glushkov(item, names, positions, follow)
            for p, wl in last.items():
                for q, wf in f2.items():
                    follow[(p, q)] = follow.get((p, q), 0.0) + wl * wf
            new_first = dict(first)
            for q, w in f2.items():
                new_first[q] = new_first.get(q, 0.0) + n * w
            new_last = dict(l2)
            for p, w in last.items():
                new_last[p] = new_last.get(p, 0.0) + n2 * w
            n, first, last = n * n2, new_first, new_last
        return n, first, last
    if kind == "alt":
        given = sum(w for w, _, _ in node[1] if w is not None)
        free = [b for b in node[1] if b[0] is None]
        share = (1.0 - given) / len(free) if free else 0.0
        n, first, last = 0.0, {}, {}
        for w, item, _ in node[1]:
            w = share if w is None else w
            n2, f2, l2 = _glushkov(item, names, positions, follow)
            n += w * n2
            for q, v in f2.items():
                first[q] = first.get(q, 0.0) + w * v
            for p, v in l2.items():
                last[p] = last.get(p, 0.0) + v
        return n, first, last
    op, item, prob = kind, node[1], node[2]
    n2, f2, l2 = _glushkov(item, names, positions, follow)
    if op == "opt":
        return (1 - prob) + prob * n2, {q: prob * v for q, v in f2.items()}, l2
    # loops (body not nullable): after each pass continue with prob, stop with 1 - prob
    for p, wl in l2.items():
        for q, wf in f2.items():
            follow[(p, q)] = follow.get((p, q), 0.0) + wl * prob * wf
    last = {p: (1 - prob) * v for p, v in l2.items()}
    if op == "star":
        return 1 - prob, {q: prob * v for q, v in f2.items()}, last
    return n2, f2, last


def _build(ast, text: str, known: Sequence[str] | None) -> Grammar:
    names: list[str] = []
    positions: list[int] = []
    follow: dict = {}
    n, first, last = _glushkov(ast, names, positions, follow)
    if known is not None:
        known_set = set(known)
        for name, pos in zip(names, positions):
            if name not in known_set:
                raise GrammarError(text, pos, f"unknown model {name!r} (known: {', '.join(sorted(known_set))})")
    P = len(names)
    init = np.zeros(P)
    for q, w in first.items():
        init[q] = w
    fin = np.zeros(P)
    for p, w in last.items():
        fin[p] = w
    fol = np.zeros((P, P))
    for (p, q), w in follow.items():
        fol[p, q] = w
    if init.sum() <= 0:
        raise GrammarError(text, 0, "the grammar only accepts the empty sequence")
    init = init / init.sum()  # the empty sequence (weight n) is not a run
    return Grammar(tuple(names), init, fol, fin, tuple(positions), text)


def parse_grammar(text: str, models: Sequence[str] | None = None) -> Grammar:
    """Parse and compile ``text``; ``models``: the known model names (None: any name).

    Raises :class:`GrammarError` (a ``ValueError``) with the position and the reason."""
    if not isinstance(text, str):
        raise ValueError(f"text: expected a string, got {type(text).__name__}")
    if models is not None:
        if isinstance(models, (str, bytes)) or not all(isinstance(m, str) for m in models):
            raise ValueError(f"models: expected a list of model names (strings), got {models!r}")
        models = list(models)
    return _build(_Parser(text).parse(), text, models)


def sequence_grammar(labels: Sequence[str]) -> Grammar:
    """The linear grammar ``l_1 l_2 ... l_n`` (one node per label; used by embedded training)."""
    if len(labels) == 0:
        raise ValueError("labels: empty label sequence")
    P = len(labels)
    init = np.zeros(P)
    init[0] = 1.0
    fol = np.zeros((P, P))
    fol[np.arange(P - 1), np.arange(1, P)] = 1.0
    fin = np.zeros(P)
    fin[-1] = 1.0
    return Grammar(tuple(labels), init, fol, fin, tuple(range(P)), " ".join(labels))


# ------------------------------------------------------------------------ edge estimation
def _forward_backward(g: Grammar, labels: Sequence[str]) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """Expected initial (P,), follow (P, P), final (P,) counts of one label sequence under the
    current edge weights (posterior over the node paths that spell it), or None if impossible."""
    names = np.asarray(g.names)
    emit = np.stack([(names == lab).astype(float) for lab in labels])  # (n, P)
    n = len(labels)
    alpha = np.zeros((n, g.n_nodes))
    alpha[0] = g.initial * emit[0]
    scale = np.zeros(n)
    scale[0] = alpha[0].sum()
    if scale[0] <= 0:
        return None
    alpha[0] /= scale[0]
    for t in range(1, n):
        alpha[t] = (alpha[t - 1] @ g.follow) * emit[t]
        scale[t] = alpha[t].sum()
        if scale[t] <= 0:
            return None
        alpha[t] /= scale[t]
    z = float(alpha[-1] @ g.final)
    if z <= 0:
        return None
    beta = np.zeros((n, g.n_nodes))
    beta[-1] = g.final / z
    for t in range(n - 2, -1, -1):
        beta[t] = (g.follow @ (emit[t + 1] * beta[t + 1])) / scale[t + 1]
    c_init = alpha[0] * beta[0]
    c_fin = alpha[-1] * g.final / z
    c_fol = np.zeros_like(g.follow)
    for t in range(n - 1):
        c_fol += alpha[t][:, None] * g.follow * (emit[t + 1] * beta[t + 1])[None, :] / scale[t + 1]
    return float(np.log(scale).sum() + np.log(z)), c_init, c_fol, c_fin


def sequence_log_prob(g: Grammar, labels: Sequence[str]) -> float:
    """log P(labels | grammar): the summed weight of the node paths that spell the label
    sequence (-inf when none does)."""
    r = _forward_backward(g, list(labels)) if len(labels) else None
    return float("-inf") if r is None else r[0]


def node_paths(g: Grammar, labels: Sequence[str]) -> bool:
    """Whether the grammar can spell the label sequence."""
    return len(labels) > 0 and _forward_backward(g, labels) is not None


def estimate_edges(
    g: Grammar, sequences: Sequence[Sequence[str]], smoothing: float = 0.5, n_iter: int = 3, strict: bool = False
) -> Grammar:
    """Re-estimate the edge probabilities from label sequences (expected edge counts, EM over
    ambiguous node paths), plus ``smoothing`` pseudo-counts on every edge the grammar allows.

    sequences: one label list per training run (consecutive labels of its track). Sequences the
    grammar cannot spell are skipped (``strict=True``: ValueError naming the first one).
    """
    if smoothing < 0:
        raise ValueError(f"smoothing: must be >= 0, got {smoothing}")
    allowed_i, allowed_f, allowed_e = g.initial > 0, g.follow > 0, g.final > 0
    cur = g
    for _ in range(max(1, n_iter)):
        ci, cf, ce = (
            smoothing * allowed_i.astype(float),
            smoothing * allowed_f.astype(float),
            smoothing * allowed_e.astype(float),
        )
        used = 0
        for k, seq in enumerate(sequences):
            r = _forward_backward(cur, list(seq)) if len(seq) else None
            if r is None:
                if strict:
                    raise ValueError(f"sequences: sequence {k} {list(seq)[:8]}... cannot be spelled by the grammar")
                continue
            used += 1
            ci, cf, ce = ci + r[1], cf + r[2], ce + r[3]
        if used == 0 and smoothing == 0:
            raise ValueError("sequences: none of the sequences fits the grammar")
        init = ci / ci.sum() if ci.sum() > 0 else g.initial
        tot = cf.sum(1) + ce
        safe = np.where(tot > 0, tot, 1.0)
        fol = np.where(tot[:, None] > 0, cf / safe[:, None], g.follow)
        fin = np.where(tot > 0, ce / safe, g.final)
        cur = Grammar(g.names, init, fol, fin, g.positions, g.text)
    return cur

"""The log-odds fault alarm (``OddsAlarm``): its statistic against a brute-force enumeration of
every path of a tiny fault network, the alarm rule against a hand-computed odds sequence, and the
same alarms online (any push size, attached) and offline from the whole run's charts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from hmm2torch.deploy import Detector, OddsAlarm
from hmm2torch.deploy.bridge import from_network
from hmm2torch.deploy.host import fault_groups
from hmm2torch.features import FeaturePipeline, SelectSensors
from hmm2torch.recognition.grammar import parse_grammar
from hmm2torch.recognition.network import compile_network

FAULT = "a.fault.stuck.s0"
OTHER = "a.fault.dead.s1"


def _recogniser(penalty: float = -1.0):
    """A network of place ``a`` and ``a`` with s0 stuck or s1 dead (2-state left-right models,
    fixed parameters), entry penalty ``penalty`` on the fault models."""
    from hmm2torch.emissions.gaussian import GaussianMixture
    from hmm2torch.model import HMM2

    models = {}
    for name, mean in (("a", (0.0, 0.0)), (FAULT, (2.0, 0.0)), (OTHER, (0.0, -2.0))):
        em = GaussianMixture(2, 1, 2, covariance_type="diag", dtype=torch.float64)
        with torch.no_grad():
            em.means.copy_(torch.tensor([mean, (mean[0] + 0.5, mean[1])], dtype=torch.float64).reshape(2, 1, 2))
            em.log_var.zero_()
        with torch.random.fork_rng():  # the transitions' random start, the same in every test
            torch.manual_seed(0)
            models[name] = HMM2(2, em, topology="left_right", end="exit")
    grammar = parse_grammar(f"(a | {FAULT} | {OTHER})+")
    net = compile_network(grammar, models, entry_penalty={"default": 0.0, FAULT: penalty, OTHER: penalty})
    pipe = FeaturePipeline([SelectSensors(["s0", "s1"])])
    pipe.bind(["s0", "s1"])
    pipe.fit([torch.zeros(4, 2)])
    return from_network(net, pipe, "place", [{"name": "s0"}, {"name": "s1"}], frame_period=0.5)


def _frames(T: int, onset: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=0.7, size=(T, 2))
    x[onset:, 0] += 2.0
    return x.astype(np.float32)


def test_odds_equal_brute_force_best_paths_by_sensor_state():
    rec = _recogniser()
    p = rec.decode_params
    model = rec.network
    N, T = model.n_states, 6
    x = _frames(T, 3)
    obs = rec.decoder().log_obs(rec.pipeline(torch.from_numpy(x))).numpy()
    ls, l1 = p.log_start.double().numpy(), p.log_trans1.double().numpy()
    mask = model.structure.dense_triples(torch.ones_like(p.log_trans2.double())) > 0
    l2 = torch.where(mask, model.structure.dense_triples(p.log_trans2.double()), float("-inf")).numpy()
    names = [rec.label_names[int(i)] for i in rec.state_labels]
    group = {"a": 0, FAULT: 1, OTHER: 2}
    best = np.full((T, 3), -np.inf)  # brute force: the best prefix score ending in each state group
    for path in itertools.product(range(N), repeat=T):
        s = ls[path[0]] + obs[0, path[0]]
        for t in range(T):
            if t == 1:
                s = s + l1[path[0], path[1]] + obs[1, path[1]]
            elif t >= 2:
                s = s + l2[path[t - 2], path[t - 1], path[t]] + obs[t, path[t]]
            g = group[names[path[t]]]
            best[t, g] = max(best[t, g], s)
    det = Detector(rec.decoder(max_lag=50))
    groups, states = fault_groups(det.traceback.pair_label, det.label_names)
    assert states == [("stuck", "s0"), ("dead", "s1")] or states == [("dead", "s1"), ("stuck", "s0")]
    order = [1 + states.index(("stuck", "s0")), 1 + states.index(("dead", "s1"))]
    for t in range(T):
        det.push(x[t])
        odds = OddsAlarm.group_odds(det.chart, groups, len(states))
        want = best[t, [1, 2]] - best[t, 0]
        np.testing.assert_allclose(odds[[order[0] - 1, order[1] - 1]], want, rtol=0, atol=1e-9)


def test_alarm_rule_on_a_hand_computed_odds_sequence():
    states = [("stuck", "s0"), ("dead", "s1")]
    odds = np.array(
        [  # frame: o(stuck s0), o(dead s1)
            [5.0, -1.0],  # 0: before first_frame, never counted
            [5.0, -1.0],  # 1: stuck 1 frame over 2.0
            [1.0, 3.0],  # 2: stuck under: its count restarts; dead 1
            [2.5, 3.0],  # 3: stuck 1; dead 2 -> alarm dead
            [3.0, 4.0],  # 4: stuck 2 -> alarm stuck; dead latched
            [-1.0, -0.5],  # 5: both <= 0: trail 1
            [-2.0, 3.0],  # 6: stuck trail 2 -> re-armed; dead's trail broken
            [3.0, -1.0],  # 7: stuck 1
            [3.0, -1.0],  # 8: stuck 2 -> second alarm
        ]
    )
    onsets = np.tile(np.array([[1, 2]]), (odds.shape[0], 1))
    onsets[7:, 0] = 6
    alarm = OddsAlarm(threshold=2.0, min_frames=2, rearm_frames=2, frame_period=0.5, first_frame=1)
    got = []
    for t in range(odds.shape[0]):
        got += [
            (t, a.kind, a.sensor, a.onset, a.onset_time, a.raised_at)
            for a in alarm.observe(t, odds[t], onsets[t], states)
        ]
    assert got == [
        (3, "dead", "s1", 2, 1.0, 3),
        (4, "stuck", "s0", 1, 0.5, 4),
        (8, "stuck", "s0", 6, 3.0, 8),
    ]
    for bad, match in (
        ({"threshold": float("nan")}, "^threshold"),
        ({"min_frames": 0}, "^min_frames"),
        ({"rearm_frames": 0}, "^rearm_frames"),
    ):
        with pytest.raises(ValueError, match=match):
            OddsAlarm(**bad)


@pytest.mark.parametrize("push", [1, 4])
def test_online_alarms_equal_offline_alarms_of_the_run(push):
    rec = _recogniser(penalty=-3.0)
    x = np.concatenate([_frames(40, 15, seed=1), _frames(30, 30, seed=2)])  # s0 stuck from 15 to 40
    dec = rec.decoder(max_lag=200)
    with torch.no_grad():
        charts, bps = dec.window(torch.from_numpy(x), torch.zeros(dec.context_rows, 2), dec.init_chart.clone())
    offline = OddsAlarm(threshold=1.0, min_frames=2, rearm_frames=3).charts(
        charts.numpy(), bps.numpy(), dec.pair_label.numpy(), dec.label_names
    )
    assert [(a.kind, a.sensor) for a in offline][:1] == [("stuck", "s0")]
    assert 15 <= offline[0].onset <= 17 and offline[0].raised_at <= 20
    det = Detector(dec)
    alarm = OddsAlarm(threshold=1.0, min_frames=2, rearm_frames=3).attach(det)
    online = []
    for s in range(0, x.shape[0], push):
        online += alarm.watch(det, det.push(x[s : s + push]))
    online += alarm.watch(det, det.flush())
    assert [(a.kind, a.sensor, a.raised_at) for a in online] == [(a.kind, a.sensor, a.raised_at) for a in offline]
    if push == 1:  # unattached, one frame per push: the same
        det2, plain = Detector(rec.decoder(max_lag=200)), OddsAlarm(threshold=1.0, min_frames=2, rearm_frames=3)
        again = []
        for t in range(x.shape[0]):
            again += plain.watch(det2, det2.push(x[t]))
        assert [tuple(a) for a in again] == [tuple(a) for a in online]

from hmm2torch.experiments.demo import left_right_demo_model, run_demo


def test_demo_decodes_its_own_samples():
    r = run_demo(n_sequences=16, length=60)
    assert r.agreement > 0.9
    assert r.frames >= 16 * 30


def test_demo_model_durations_are_the_papers_two_parameter_shape():
    m = left_right_demo_model()
    pmf = m.duration_pmf(1, 10).double()
    assert abs(float(pmf[1]) - 0.4) < 1e-6  # 1 - a_ijj
    assert abs(float(pmf[3] / pmf[2]) - 0.85) < 1e-6  # geometric decay a_jjj


def test_demo_clock_starts_after_a_warm_up_call(monkeypatch):
    """The printed decode time excludes kernel compilation: the model runs once before the clock starts."""
    from hmm2torch.experiments import demo
    from hmm2torch.model import HMM2

    events: list[str] = []
    real_ll, real_clock = HMM2.log_likelihood, demo.time.perf_counter
    monkeypatch.setattr(HMM2, "log_likelihood", lambda self, *a, **k: (events.append("ll"), real_ll(self, *a, **k))[1])
    monkeypatch.setattr(demo.time, "perf_counter", lambda: (events.append("clock"), real_clock())[1])
    r = run_demo(n_sequences=4, length=20)
    assert events.count("ll") == 2 and events.index("ll") < events.index("clock")
    assert r.seconds > 0


def test_demo_warm_up_runs_the_timed_batch_itself(monkeypatch):
    """The warm-up call takes the same batch as the timed one, so the kernel variants that batch's
    size picks (lanes rather than one sequence per thread) are compiled before the clock starts."""
    from hmm2torch.experiments import demo
    from hmm2torch.model import HMM2

    shapes: list[tuple] = []
    real_vit = HMM2.viterbi
    monkeypatch.setattr(
        HMM2, "viterbi", lambda self, x, *a, **k: (shapes.append(tuple(x.shape)), real_vit(self, x, *a, **k))[1]
    )
    demo.run_demo(n_sequences=40, length=20)
    assert len(shapes) == 2 and shapes[0] == shapes[1] == (40, 20, 3)

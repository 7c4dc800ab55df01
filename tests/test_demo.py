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

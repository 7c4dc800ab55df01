"""Robot simulators that write labelled corpora (indoor corridor sonar, outdoor rover), with
optional sensor and wheel faults (:mod:`hmm2torch.sim.faults`)."""

"""Robot simulators that write labelled corpora (indoor corridor sonar, outdoor rover)."""

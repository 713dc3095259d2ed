"""Adversarial search for counterexamples inside a campaign's declared support, and their
shrinking to minimal ones (``python -m ncsverify falsify``)."""

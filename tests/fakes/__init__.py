"""Fakes and simulated devices used only by the tests."""

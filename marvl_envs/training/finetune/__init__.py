"""Scene-view decomposition fine-tuning (paper section 3.1, Appendix C)."""

__all__: list[str] = []  # the package's API is its submodules

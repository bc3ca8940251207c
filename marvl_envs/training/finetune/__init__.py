"""Scene-view decomposition fine-tuning (paper section 3.1, Appendix C)."""

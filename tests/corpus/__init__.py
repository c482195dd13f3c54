"""The bad-input corpus (built by build.py; run by tests/test_bad_input_corpus.py)."""

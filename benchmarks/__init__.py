"""Speed and scaling measurements (run as modules: python -m benchmarks.verify); not timed tests."""

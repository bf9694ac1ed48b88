"""Test helpers of the deployment tests: a scripted message run, Linux network namespaces."""

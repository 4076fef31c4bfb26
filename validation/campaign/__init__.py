"""The pieces of the fault campaign (validation/fault_campaign.py) that the reliability tests
(tests/test_reliability_*.py, tests/test_run_*.py) run too, with fewer trials: `labkit run` as a
subprocess watched through its console, the table simulator's command log, exit paths, kill -9
trials, simulators outside the run, byte corruption, fuzzed bad input."""

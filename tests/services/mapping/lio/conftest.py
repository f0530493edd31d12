import os
import sys

# the synthetic data generator (lio_synth.py) lives next to the tests
sys.path.insert(0, os.path.dirname(__file__))

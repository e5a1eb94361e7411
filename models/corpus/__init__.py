"""The synthesised talking-head corpus: espeak-ng speech with speech-coupled head motion.

Modules: ``speakers`` (per-speaker voice and motion style), ``synth`` (sentences and speech),
``prosody`` (acoustic events measured from the audio), ``motion`` (gestures and drift),
``generate`` (whole corpus, deterministic from a seed, in parallel) and ``calibrate``
(statistics of the generated motion against real head-motion statistics).
"""

"""Training of the shipped models: corpus loading, the post-filter autoencoder, the MFCC
regressor, ONNX export with model cards, the architecture study and the report.

Modules: ``loaders`` (user and synthesised corpora, checked file by file), ``data``
(features, normalisation, frame and window tables), ``autoencoder`` and ``regressor``
(torch models and their training loops), ``export`` (ONNX + JSON card), ``train`` (the
whole pipeline behind ``headsync train``), ``study`` (the paper's Tables 1 and 2),
``evaluate`` (test-split metrics through the runtime's filters) and ``report``
(models/REPORT.md and its figures). torch is needed here only, never at run time.
"""

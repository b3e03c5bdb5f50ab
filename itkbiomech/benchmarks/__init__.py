"""The ``itkbiomech bench`` suites: speed measurements with a baseline run in the same process.

One module per suite (:mod:`~itkbiomech.benchmarks.mechanics`,
:mod:`~itkbiomech.benchmarks.contact`,
:mod:`~itkbiomech.benchmarks.transforms`,
:mod:`~itkbiomech.benchmarks.blockmatching`,
:mod:`~itkbiomech.benchmarks.drr`), each with a ``run_*_benchmark``
returning a JSON-able dict and a ``format_*_benchmark`` table;
:mod:`~itkbiomech.benchmarks.common` records the machine. Speed is measured
here, never asserted in tests; the measured figures are in the repository's
``benchmarks/README.md``.
"""

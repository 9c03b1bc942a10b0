"""drs-scan system level: the ``drs`` command line, launch, evaluation and reports."""

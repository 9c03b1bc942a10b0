"""spectro: the DRS spectrometer service.

Spectrometer backends (:mod:`.sim` physical forward model on the Monte Carlo reflectance table
of :mod:`.mc_table`, built by :mod:`.mc_build`; :mod:`.seabreeze_backend` real device),
dark/white calibration (:mod:`.calibration`), the seed's processing (:mod:`.processing`),
crash-safe MCAP session recordings (:mod:`.recording`), manual-vs-automatic analysis
(:mod:`.analysis`) and the service itself (:mod:`.service`).
"""

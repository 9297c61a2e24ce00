"""What users run: offline estimation of logs (``pipeline``, ``estimate_logs``), friction fits of logs
(``fit_logs``), MJX validation (``validate``), closed-loop runs and the demo (``control_run``, ``demo``),
figures (``plots``) and the ``texterity`` command line (``cli``)."""

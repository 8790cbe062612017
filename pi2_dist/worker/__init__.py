"""Worker side: regenerate noise from seeds, run rollouts, report costs."""

# The stage does nothing; the host pipeline runs unchanged.
enabled: false

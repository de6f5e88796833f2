"""Training, kept apart from the registrars it trains: `pairs.py` makes PREDATOR's training pairs
from the synthetic furniture (`synth`), `predator.py` is the trainer and its command
(`python -m conceptgraphs_refobj.training.predator`). Nothing in `registration` imports this."""

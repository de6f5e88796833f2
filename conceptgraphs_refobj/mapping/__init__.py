"""A compact, ConceptGraphs-like incremental mapper for Replica-layout sequences."""

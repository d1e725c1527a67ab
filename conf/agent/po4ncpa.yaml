# PO4NCPA (placeholder until the agent lands).
name: po4ncpa

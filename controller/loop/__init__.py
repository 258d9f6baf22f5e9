"""The fixed-period tick and what runs inside it: supervisor, recorder, references, the motion acceptance check."""

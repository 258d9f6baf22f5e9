"""The paper's NCTF design procedure (section 3.2): the open-loop experiment and steps I-IV."""

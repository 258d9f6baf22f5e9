"""The control laws of the paper (CM / AR-CM NCTF, PDDO-A/B) and the files they consume; flat, allocation-free step()."""

"""What a plan writes: images on the CT grid, report.json / .md / .html and the viewers' files,
all atomically. May import core, io, case and engine."""

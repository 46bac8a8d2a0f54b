"""The project's vocabulary and shared maths: exceptions, the one grid type, binomial bounds,
rigid point registration and point files. Imports nothing of margins or errormodels."""

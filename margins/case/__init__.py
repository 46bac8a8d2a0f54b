"""What the user asked: the case file's schema, the simulation settings, the error budget and the
loaded case (structures, target, CT). May import margins.core, margins.io and errormodels."""

//! Camera models, minimal solvers, robust estimation and refinement.

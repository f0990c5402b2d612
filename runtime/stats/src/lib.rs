//! Streaming feature-sum statistics and LUMOS-LIN undo-map fitting.
//!
//! Main types:
//!
//! * [`StepAccumulator`] ([`accumulate`]): per-step counts, sums and sums of squares of
//!   the observations of one job (open-loop action sequence), fed batch by batch; yields
//!   the feature sums `psihat_h = sum_{t<h} mean_t` and their variance.
//! * [`Equations`] and [`fit_lin`] ([`fit`]): stack source/target feature sums of one or
//!   more jobs and solve `psibar^S_h ~= A psihat^T_h (+ h b)` by a truncated (optionally
//!   ridge-regularised) SVD, returning a [`LinFit`] with [`FitDiagnostics`]
//!   (conditioning, rank, residuals) and the identified [`RowSpace`].
//! * [`jackknife_max_bound`] ([`bound`]): a delete-one-group jackknife confidence bound on
//!   `||W_hat - W*||_max`, from fits that each leave one group of rollouts out.
//! * [`prune_fit`] ([`prune`]): a fit reduced to the coefficients (in the design's
//!   singular basis) that the calibration determines, by a jackknife t-test over groups of
//!   rollouts.
//! * [`ridge_scale`] and [`choose_twin_ridge`] ([`twin`]): a ridge chosen on the source
//!   calibrated against itself (the twin, whose truth is the identity) carried over to
//!   the target.
//! * [`Criterion`] and [`score`] ([`criterion`]): how identifiable a design is
//!   (`lambda_min` or `ln det` of the fit's `Sigma`), for designing action sequences.
//! * [`UndoMap`] ([`map_file`]): the versioned JSON file a fitted map is saved to
//!   atomically and loaded from with field-level validation; [`MlpUndoMap`] is the
//!   non-linear (LUMOS) kind, [`AnyUndoMap`] loads either, and [`Undo`] is the trait
//!   both are used through.
#![deny(missing_docs)]

pub mod accumulate;
pub mod bound;
pub mod criterion;
pub mod fit;
pub mod json_file;
pub mod map_file;
pub mod prune;
pub mod twin;

pub use accumulate::{AccumulateError, BatchOutcome, RejectReason, StepAccumulator};
pub use bound::{jackknife_max_bound, student_t_quantile, BoundError, MaxErrorBound};
pub use criterion::{score, Criterion, Score};
pub use fit::{
    fit_lin, lift, lift_into, undo_error_max, Equations, FitDiagnostics, FitError, LinFit,
    LinFitOptions, Regress, RowSpace, UndoError, Weights, NOISE_PER_COMPONENT_MAX_UNKNOWNS,
};
pub use prune::{prune_fit, PruneError, PruneReport};
pub use twin::{choose as choose_twin_ridge, ridge_scale, TwinError, DEFAULT_TWIN_RIDGES};
pub use map_file::{AnyUndoMap, MapFileError, MlpExtrapolation, MlpLayer, MlpSkip, MlpTraining, MlpUndoMap, Normalisation, Undo, UndoMap};

#[cfg(test)]
mod tests;

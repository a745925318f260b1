//! `Σ_E`, the external covariance of EU-KGRL (method.md §11), as one scenario's typed value: an
//! `O × O` symmetric positive-definite matrix in the primitive's output frame and units (m² for
//! positions, rad² for angles), checked once, where it is made (a flag, an estimate, a default),
//! so that nothing downstream checks it again.

use nalgebra::{DMatrix, SMatrix};

use super::eu::SigmaE;

/// Why numbers are not a `Σ_E`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SigmaEError {
    #[error("needs {o} numbers (a diagonal) or {full} ({o}×{o}, row-major), got {got}", full = o * o)]
    Length { o: usize, got: usize },
    #[error("non-finite entry in {0:?}")]
    NonFinite(Vec<f64>),
    #[error("is not symmetric (largest |Σ − Σᵀ| = {0:e})")]
    NotSymmetric(f64),
    #[error("is not positive definite (eigenvalues {0:?})")]
    NotPositiveDefinite(Vec<f64>),
}

/// A checked `Σ_E` of dimension `O` (2 in the 2-D scene, 6 for `[x y z a_z a_y a_x]` poses).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalCovariance<const O: usize>(SMatrix<f64, O, O>);

impl<const O: usize> ExternalCovariance<O> {
    /// `m` if it is finite, symmetric (to `1e-12` of its largest entry) and positive definite.
    pub fn new(m: SMatrix<f64, O, O>) -> Result<Self, SigmaEError> {
        if !m.iter().all(|v| v.is_finite()) {
            return Err(SigmaEError::NonFinite(m.transpose().iter().copied().collect()));
        }
        let asymmetry = (m - m.transpose()).abs().max();
        if asymmetry > 1e-12 * m.abs().max() {
            return Err(SigmaEError::NotSymmetric(asymmetry));
        }
        // Dynamic storage: nalgebra's factorisations of a generic `SMatrix<O, O>` need bounds a
        // const `O` cannot name.
        let d = DMatrix::from_iterator(O, O, m.iter().copied());
        if d.clone().cholesky().is_none() {
            let eig = d.symmetric_eigen().eigenvalues;
            return Err(SigmaEError::NotPositiveDefinite(eig.iter().copied().collect()));
        }
        Ok(Self(m))
    }

    /// From `O × O` numbers in row-major order.
    pub fn from_row_major(v: &[f64]) -> Result<Self, SigmaEError> {
        if v.len() != O * O {
            return Err(SigmaEError::Length { o: O, got: v.len() });
        }
        Self::new(SMatrix::from_row_slice(v))
    }

    /// The symmetric part `(M + Mᵀ)/2` of `O × O` row-major numbers, if positive definite: for a
    /// block of a received estimate's covariance, whose symmetry the protocol has checked to its
    /// own tolerance (`kgrl_protocol::COVARIANCE_TOLERANCE`), looser than [`Self::new`]'s.
    pub fn symmetric_part(v: &[f64]) -> Result<Self, SigmaEError> {
        if v.len() != O * O {
            return Err(SigmaEError::Length { o: O, got: v.len() });
        }
        let m = SMatrix::<f64, O, O>::from_row_slice(v);
        Self::new(m * 0.5 + m.transpose() * 0.5)
    }

    /// From a flag's numbers: `O` (the diagonal) or `O × O` (row-major).
    pub fn from_flag(v: &[f64]) -> Result<Self, SigmaEError> {
        match v.len() {
            n if n == O => Self::new(SMatrix::from_diagonal(&nalgebra::SVector::from_column_slice(v))),
            n if n == O * O => Self::from_row_major(v),
            got => Err(SigmaEError::Length { o: O, got }),
        }
    }

    /// The matrix, m² / rad².
    pub fn matrix(&self) -> &SMatrix<f64, O, O> {
        &self.0
    }

    /// Its entries in row-major order (`O × O` numbers).
    pub fn row_major(&self) -> Vec<f64> {
        self.0.transpose().iter().copied().collect()
    }

    /// As the primitive takes it: one constant matrix for every reference index.
    pub fn sigma_e(&self) -> SigmaE {
        SigmaE::Constant(DMatrix::from_iterator(O, O, self.0.iter().copied()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checks_name_what_is_wrong() {
        let ok = ExternalCovariance::<2>::from_flag(&[1e-3, 2e-4, 2e-4, 5e-4]).unwrap();
        assert_eq!(ok.row_major(), [1e-3, 2e-4, 2e-4, 5e-4]);
        assert_eq!(ok.matrix()[(0, 1)], 2e-4);
        let diag = ExternalCovariance::<2>::from_flag(&[1e-3, 5e-4]).unwrap();
        assert_eq!(diag.row_major(), [1e-3, 0.0, 0.0, 5e-4]);
        assert_eq!(ExternalCovariance::<2>::from_flag(&[1.0; 3]), Err(SigmaEError::Length { o: 2, got: 3 }));
        assert!(matches!(
            ExternalCovariance::<2>::from_flag(&[1e-3, 2e-4, 0.0, 5e-4]),
            Err(SigmaEError::NotSymmetric(_))
        ));
        assert!(matches!(
            ExternalCovariance::<2>::from_flag(&[1e-3, 0.0, 0.0, -1e-3]),
            Err(SigmaEError::NotPositiveDefinite(_))
        ));
        assert!(matches!(
            ExternalCovariance::<2>::from_flag(&[f64::NAN, 1.0]),
            Err(SigmaEError::NonFinite(_))
        ));
        // Entries near f64::MAX: the symmetry test neither overflows nor lets it pass.
        let huge = [f64::MAX, 0.0, f64::MAX / 2.0, f64::MAX];
        assert!(ExternalCovariance::<2>::from_flag(&huge).is_err());
        let e = ExternalCovariance::<6>::from_flag(&[1.0; 5]).unwrap_err().to_string();
        assert_eq!(e, "needs 6 numbers (a diagonal) or 36 (6×6, row-major), got 5");
    }

    /// An estimate's block within the protocol's tolerance is taken by its symmetric part.
    #[test]
    fn an_estimates_block_is_symmetrised() {
        let v = [1e-6, 2e-7 + 1e-12, 2e-7, 1e-6];
        assert!(
            ExternalCovariance::<2>::from_row_major(&v).is_err(),
            "asymmetric beyond 1e-12 of the largest"
        );
        let s = ExternalCovariance::<2>::symmetric_part(&v).unwrap();
        let m = s.matrix();
        assert_eq!(m[(0, 1)], m[(1, 0)]);
        assert!((m[(0, 1)] - (2e-7 + 0.5e-12)).abs() < 1e-20);
    }

    /// The primitive's matrix is the same matrix, in its own (column-major) storage.
    #[test]
    fn sigma_e_keeps_the_entries_in_place() {
        let s = ExternalCovariance::<2>::from_flag(&[4.0, 1.0, 1.0, 3.0]).unwrap();
        let SigmaE::Constant(m) = s.sigma_e() else { panic!("a constant Σ_E") };
        assert_eq!((m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)]), (4.0, 1.0, 1.0, 3.0));
    }
}

//! The small dense linear algebra the fits need, in f64: Gauss-Jordan inversion of N x N
//! matrices with partial pivoting and a condition estimate, matrix products on fixed arrays,
//! and a dense solver for the response fit's normal equations. Nothing here is on a per-frame
//! path.

/// Why a matrix could not be inverted.
#[derive(Debug, Clone, PartialEq)]
pub enum LinalgError {
    /// A pivot vanished: the matrix is singular (to working precision).
    Singular { column: usize },
    /// The matrix has a non-finite entry.
    NotFinite,
}

/// Relative pivot size below which a matrix counts as singular: a few hundred ulps of the
/// largest entry, far below any pivot of a well-posed fit (whose condition is checked
/// separately) and far above rounding noise.
const PIVOT_EPS: f64 = 1e-13;

/// Inverts `m` by Gauss-Jordan elimination with partial (row) pivoting.
///
/// Returns the inverse and the 1-norm condition number `||m||_1 ||m^-1||_1`.
pub fn invert<const N: usize>(m: &[[f64; N]; N]) -> Result<([[f64; N]; N], f64), LinalgError> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(LinalgError::NotFinite);
    }
    let scale = m.iter().flatten().fold(0.0f64, |acc, v| acc.max(v.abs()));
    if scale == 0.0 {
        return Err(LinalgError::Singular { column: 0 });
    }
    let mut a = *m;
    let mut inv = [[0.0; N]; N];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..N {
        // Partial pivoting: the largest remaining entry of this column.
        let (pivot_row, pivot_abs) =
            (col..N)
                .map(|r| (r, a[r][col].abs()))
                .fold(
                    (col, -1.0),
                    |best, cur| if cur.1 > best.1 { cur } else { best },
                );
        if pivot_abs <= PIVOT_EPS * scale {
            return Err(LinalgError::Singular { column: col });
        }
        a.swap(col, pivot_row);
        inv.swap(col, pivot_row);
        let p = a[col][col];
        for j in 0..N {
            a[col][j] /= p;
            inv[col][j] /= p;
        }
        for r in 0..N {
            if r != col {
                let f = a[r][col];
                if f != 0.0 {
                    for j in 0..N {
                        a[r][j] -= f * a[col][j];
                        inv[r][j] -= f * inv[col][j];
                    }
                }
            }
        }
    }
    let cond = norm1(m) * norm1(&inv);
    Ok((inv, cond))
}

/// The 1-norm (largest column sum of absolute values) of an R x C matrix.
pub fn norm1<const R: usize, const C: usize>(m: &[[f64; C]; R]) -> f64 {
    (0..C)
        .map(|j| (0..R).map(|i| m[i][j].abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// The product of an R x K and a K x C matrix.
pub fn matmul<const R: usize, const K: usize, const C: usize>(
    a: &[[f64; K]; R],
    b: &[[f64; C]; K],
) -> [[f64; C]; R] {
    let mut out = [[0.0; C]; R];
    for i in 0..R {
        for j in 0..C {
            out[i][j] = (0..K).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// The transpose of an R x C matrix.
pub fn transpose<const R: usize, const C: usize>(a: &[[f64; C]; R]) -> [[f64; R]; C] {
    let mut out = [[0.0; R]; C];
    for i in 0..R {
        for j in 0..C {
            out[j][i] = a[i][j];
        }
    }
    out
}

/// `m v` for an R x C matrix and a C-vector.
pub fn matvec<const R: usize, const C: usize>(m: &[[f64; C]; R], v: &[f64; C]) -> [f64; R] {
    let mut out = [0.0; R];
    for i in 0..R {
        out[i] = (0..C).map(|j| m[i][j] * v[j]).sum();
    }
    out
}

/// Solves the dense n x n system `a x = b` in place (row-major `a`, `b` becomes `x`) by Gaussian
/// elimination with partial pivoting.
pub fn solve_dense(n: usize, a: &mut [f64], b: &mut [f64]) -> Result<(), LinalgError> {
    assert_eq!(a.len(), n * n, "solve_dense: matrix is not n x n");
    assert_eq!(b.len(), n, "solve_dense: right-hand side is not n long");
    if a.iter().chain(b.iter()).any(|v| !v.is_finite()) {
        return Err(LinalgError::NotFinite);
    }
    let scale = a.iter().fold(0.0f64, |acc, v| acc.max(v.abs()));
    if scale == 0.0 {
        return Err(LinalgError::Singular { column: 0 });
    }
    for col in 0..n {
        let mut pivot_row = col;
        for r in col + 1..n {
            if a[r * n + col].abs() > a[pivot_row * n + col].abs() {
                pivot_row = r;
            }
        }
        if a[pivot_row * n + col].abs() <= PIVOT_EPS * scale {
            return Err(LinalgError::Singular { column: col });
        }
        if pivot_row != col {
            for j in 0..n {
                a.swap(col * n + j, pivot_row * n + j);
            }
            b.swap(col, pivot_row);
        }
        let p = a[col * n + col];
        for r in col + 1..n {
            let f = a[r * n + col] / p;
            if f != 0.0 {
                for j in col..n {
                    a[r * n + j] -= f * a[col * n + j];
                }
                b[r] -= f * b[col];
            }
        }
    }
    for col in (0..n).rev() {
        let mut s = b[col];
        for j in col + 1..n {
            s -= a[col * n + j] * b[j];
        }
        b[col] = s / a[col * n + col];
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invert_known_3x3() {
        // Worked by hand: [[2,0,0],[0,0,4],[0,1,0]]^-1 = [[1/2,0,0],[0,0,1],[0,1/4,0]]; the zero
        // pivot in column 1 forces a row swap.
        let m = [[2.0, 0.0, 0.0], [0.0, 0.0, 4.0], [0.0, 1.0, 0.0]];
        let (inv, cond) = invert(&m).unwrap();
        assert_eq!(inv, [[0.5, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.25, 0.0]]);
        // ||m||_1 = 4, ||m^-1||_1 = 1.
        assert!((cond - 4.0).abs() < 1e-12);
    }

    #[test]
    fn invert_4x4_times_original_is_identity() {
        let m = [
            [4.0, -2.0, 1.0, 0.5],
            [1.0, 3.0, -1.0, 2.0],
            [0.0, 1.0, 5.0, -1.0],
            [2.0, 0.0, 1.0, 6.0],
        ];
        let (inv, _) = invert(&m).unwrap();
        let id = matmul(&m, &inv);
        for (i, row) in id.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-14, "({i},{j}) = {v}");
            }
        }
    }

    #[test]
    fn singular_and_nan_are_errors() {
        let m = [[1.0, 2.0], [2.0, 4.0]];
        assert!(matches!(invert(&m), Err(LinalgError::Singular { .. })));
        let m = [[1.0, f64::NAN], [0.0, 1.0]];
        assert_eq!(invert(&m), Err(LinalgError::NotFinite));
    }

    #[test]
    fn solve_dense_matches_hand_solution() {
        // x + y = 3, 2x - y = 0 -> x = 1, y = 2 (first pivot is swapped to the 2).
        let mut a = vec![1.0, 1.0, 2.0, -1.0];
        let mut b = vec![3.0, 0.0];
        solve_dense(2, &mut a, &mut b).unwrap();
        assert!(
            (b[0] - 1.0).abs() < 1e-15 && (b[1] - 2.0).abs() < 1e-15,
            "{b:?}"
        );
        let mut a = vec![1.0, 1.0, 1.0, 1.0];
        let mut b = vec![1.0, 2.0];
        assert!(solve_dense(2, &mut a, &mut b).is_err());
    }
}

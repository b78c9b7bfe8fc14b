//! The forward and backward substitutions of a frame's solve, over faer's
//! supernodal Cholesky factor, for exactly three right-hand sides.
//!
//! Per supernode, its rows (the diagonal block, then the pattern rows) are
//! gathered coordinate-major into `u`, and the supernode's column-major
//! values are read in panels of four columns, once each and in memory
//! order: the forward sweep updates every row below a panel, the backward
//! sweep takes four dot products per pass over those rows. Each coefficient
//! is loaded once for all three coordinates, which is what faer's generic
//! solve (one matmul call per supernode, any number of columns) does not
//! exploit for n×3.
//!
//! Two kernel sets: explicit AVX2 + FMA through `pulp`'s safe wrappers,
//! chosen at run time when the CPU has them, and portable Rust for the rest
//! (LLVM's auto-vectoriser turns the dot-product panel into shuffles, so the
//! explicit set is about twice as fast). Both are tested against each other
//! and against faer.

use faer::sparse::linalg::cholesky::supernodal::SymbolicSupernodalCholesky;

/// Which kernel set to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Isa {
    /// AVX2 + FMA when the CPU has them, else portable.
    Best,
    /// Portable Rust (tests compare it with `Best`).
    #[cfg_attr(not(test), allow(dead_code))]
    Portable,
}

/// Solves `L Lᵀ x = y` in place; `y` is in the factor's (permuted) order,
/// `u` is scratch.
pub(super) fn run<T: Coeff>(
    sn: &SymbolicSupernodalCholesky<usize>,
    values: &[T],
    y: &mut [[f64; 3]],
    u: &mut [Vec<f64>; 3],
    isa: Isa,
) {
    let sw = Sweeps { sn, values, y, u };
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Best
        && let Some(simd) = pulp::x86::V3::try_new()
    {
        simd.vectorize(Avx2Sweeps(simd, sw));
        return;
    }
    let _ = isa;
    pulp::Arch::new().dispatch(sw);
}

/// A stored factor coefficient, widened to f64 for arithmetic.
pub(super) trait Coeff: Copy {
    fn wide(self) -> f64;
    /// Four values widened into one AVX register.
    #[cfg(target_arch = "x86_64")]
    fn wide4(simd: pulp::x86::V3, c: [Self; 4]) -> pulp::f64x4;
}

impl Coeff for f64 {
    #[inline(always)]
    fn wide(self) -> f64 {
        self
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn wide4(_simd: pulp::x86::V3, c: [f64; 4]) -> pulp::f64x4 {
        pulp::f64x4(c[0], c[1], c[2], c[3])
    }
}

impl Coeff for f32 {
    #[inline(always)]
    fn wide(self) -> f64 {
        f64::from(self)
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn wide4(simd: pulp::x86::V3, c: [f32; 4]) -> pulp::f64x4 {
        simd.convert_f32x4_to_f64x4(pulp::f32x4(c[0], c[1], c[2], c[3]))
    }
}

/// The two triangular sweeps over faer's supernodal `L`, compiled once per
/// instruction set through `pulp` (safe runtime dispatch; AVX2+FMA where
/// the CPU has it).
struct Sweeps<'a, T> {
    sn: &'a SymbolicSupernodalCholesky<usize>,
    values: &'a [T],
    y: &'a mut [[f64; 3]],
    u: &'a mut [Vec<f64>; 3],
}

impl<T: Coeff> pulp::WithSimd for Sweeps<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        sweeps(Portable, self);
    }
}

/// The sweeps with the AVX2 + FMA kernels, as a `pulp` operation: pulp's
/// `V3::vectorize` calls `call` (always inlined, as is everything it
/// calls) inside its own `#[target_feature(enable = "avx2,fma")]`
/// function, so the kernels are compiled for AVX2 + FMA there by
/// construction, not by an inlining decision about a closure's call
/// operator (which several codegen units could undo).
#[cfg(target_arch = "x86_64")]
struct Avx2Sweeps<'a, T>(pulp::x86::V3, Sweeps<'a, T>);

#[cfg(target_arch = "x86_64")]
impl<T: Coeff> pulp::NullaryFnOnce for Avx2Sweeps<'_, T> {
    type Output = ();

    #[inline(always)]
    fn call(self) {
        sweeps(avx::Avx2(self.0), self.1);
    }
}

/// The two dense kernels of the sweeps, per instruction set.
trait Kernels: Copy {
    /// `u_q[r] -= Σ_a c[a][r - from] · x[a][q]` for rows `from..ld`.
    fn update<T: Coeff>(
        self,
        c: &[&[T]; PANEL],
        x: &[[f64; 3]; PANEL],
        u: &mut [Vec<f64>; 3],
        from: usize,
        ld: usize,
    );
    /// `[a][q] = Σ_r c[a][r - from] · u_q[r]` over rows `from..ld`.
    fn dots<T: Coeff>(
        self,
        c: &[&[T]; PANEL],
        u: &[Vec<f64>; 3],
        from: usize,
        ld: usize,
    ) -> [[f64; 3]; PANEL];
}

/// Plain Rust the compiler vectorises as it can (any CPU).
#[derive(Clone, Copy)]
struct Portable;

impl Kernels for Portable {
    #[inline(always)]
    fn update<T: Coeff>(
        self,
        c: &[&[T]; PANEL],
        x: &[[f64; 3]; PANEL],
        u: &mut [Vec<f64>; 3],
        from: usize,
        ld: usize,
    ) {
        panel_update(c, x, u, from, ld);
    }

    #[inline(always)]
    fn dots<T: Coeff>(
        self,
        c: &[&[T]; PANEL],
        u: &[Vec<f64>; 3],
        from: usize,
        ld: usize,
    ) -> [[f64; 3]; PANEL] {
        panel_dots(c, u, from, ld)
    }
}

/// Forward then backward substitution over the whole factor.
#[inline(always)]
fn sweeps<K: Kernels, T: Coeff>(kern: K, sw: Sweeps<'_, T>) {
    {
        let Sweeps { sn, values, y, u } = sw;
        let cpv = sn.col_ptr_for_val();
        let begin = sn.supernode_begin();
        let end = sn.supernode_end();
        let ns = sn.n_supernodes();
        // Per supernode, `u` holds its k diagonal rows then its m pattern
        // rows, coordinate-major; the supernode's values (column-major,
        // leading dimension k + m) are then read panel by panel, in order.
        // Forward: L z = b.
        for s in 0..ns {
            let (c0, k) = (begin[s], end[s] - begin[s]);
            let pat = sn.supernode(s).pattern();
            let ld = k + pat.len();
            let vals = &values[cpv[s]..cpv[s + 1]];
            let (head, tail) = y.split_at_mut(c0 + k);
            let xs = &mut head[c0..];
            for (q, uq) in u.iter_mut().enumerate() {
                uq.clear();
                uq.extend(xs.iter().map(|v| v[q]));
                uq.resize(ld, 0.0);
            }
            let mut j = 0;
            while j < k {
                let w = (k - j).min(PANEL);
                // The w×w diagonal block, by substitution.
                let mut x = [[0.0f64; 3]; PANEL];
                for a in 0..w {
                    let col = &vals[(j + a) * ld..];
                    let piv = col[j + a].wide();
                    for (q, uq) in u.iter_mut().enumerate() {
                        let v = uq[j + a] / piv;
                        uq[j + a] = v;
                        x[a][q] = v;
                        for b in a + 1..w {
                            uq[j + b] -= col[j + b].wide() * v;
                        }
                    }
                }
                // Every row below the block: u -= L[r, j..j+w] x.
                let mut c: [&[T]; PANEL] = [&[]; PANEL];
                for (a, ca) in c.iter_mut().enumerate() {
                    // Past the last column: repeat column j with x = 0.
                    let jj = if a < w { j + a } else { j };
                    *ca = &vals[jj * ld + j + w..(jj + 1) * ld];
                }
                kern.update(&c, &x, u, j + w, ld);
                j += w;
            }
            for (i, v) in xs.iter_mut().enumerate() {
                *v = [u[0][i], u[1][i], u[2][i]];
            }
            let off = c0 + k;
            for (r, &p) in pat.iter().enumerate() {
                let yp = &mut tail[p - off];
                yp[0] += u[0][k + r];
                yp[1] += u[1][k + r];
                yp[2] += u[2][k + r];
            }
        }
        // Backward: Lᵀ x = z.
        for s in (0..ns).rev() {
            let (c0, k) = (begin[s], end[s] - begin[s]);
            let pat = sn.supernode(s).pattern();
            let ld = k + pat.len();
            let vals = &values[cpv[s]..cpv[s + 1]];
            let (head, tail) = y.split_at_mut(c0 + k);
            let xs = &mut head[c0..];
            let off = c0 + k;
            for (q, uq) in u.iter_mut().enumerate() {
                uq.clear();
                uq.extend(xs.iter().map(|v| v[q]));
                uq.extend(pat.iter().map(|&p| tail[p - off][q]));
            }
            // Panels from the last: their rows below are already final.
            let mut hi = k;
            while hi > 0 {
                let w = hi.min(PANEL);
                let j = hi - w;
                let mut c: [&[T]; PANEL] = [&[]; PANEL];
                for (a, ca) in c.iter_mut().enumerate() {
                    let jj = if a < w { j + a } else { j };
                    *ca = &vals[jj * ld + hi..(jj + 1) * ld];
                }
                let dots = kern.dots(&c, u, hi, ld);
                for a in 0..w {
                    for (q, uq) in u.iter_mut().enumerate() {
                        uq[j + a] -= dots[a][q];
                    }
                }
                // The w×w diagonal block (transposed), by back substitution.
                for a in (0..w).rev() {
                    let col = &vals[(j + a) * ld..];
                    let piv = col[j + a].wide();
                    for uq in u.iter_mut() {
                        let mut v = uq[j + a];
                        for b in a + 1..w {
                            v -= col[j + b].wide() * uq[j + b];
                        }
                        uq[j + a] = v / piv;
                    }
                }
                hi = j;
            }
            for (i, v) in xs.iter_mut().enumerate() {
                *v = [u[0][i], u[1][i], u[2][i]];
            }
        }
    }
}

/// Explicit AVX2 + FMA kernels (x86-64 with those features, checked at run
/// time): LLVM's auto-vectoriser turns the portable dot-product panel into
/// shuffles, and these two loops are the whole solve.
#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{Coeff, Kernels, PANEL};
    use pulp::f64x4;
    use pulp::x86::V3;

    #[inline(always)]
    fn load(v: &[f64; 4]) -> f64x4 {
        f64x4(v[0], v[1], v[2], v[3])
    }

    #[inline(always)]
    fn store(v: f64x4, out: &mut [f64; 4]) {
        *out = [v.0, v.1, v.2, v.3];
    }

    #[derive(Clone, Copy)]
    pub(super) struct Avx2(pub(super) V3);

    impl Kernels for Avx2 {
        #[inline(always)]
        fn update<T: Coeff>(
            self,
            c: &[&[T]; PANEL],
            x: &[[f64; 3]; PANEL],
            u: &mut [Vec<f64>; 3],
            from: usize,
            ld: usize,
        ) {
            let simd = self.0;
            let rows = ld - from;
            let [u0, u1, u2] = &mut *u;
            let (u0, u1, u2) = (&mut u0[from..ld], &mut u1[from..ld], &mut u2[from..ld]);
            let mut nx = [[f64x4(0.0, 0.0, 0.0, 0.0); 3]; PANEL];
            for a in 0..PANEL {
                for q in 0..3 {
                    nx[a][q] = simd.splat_f64x4(-x[a][q]);
                }
            }
            let (c0, _) = c[0][..rows].as_chunks::<4>();
            let (c1, _) = c[1][..rows].as_chunks::<4>();
            let (c2, _) = c[2][..rows].as_chunks::<4>();
            let (c3, _) = c[3][..rows].as_chunks::<4>();
            let (v0, _) = u0.as_chunks_mut::<4>();
            let (v1, _) = u1.as_chunks_mut::<4>();
            let (v2, _) = u2.as_chunks_mut::<4>();
            let n4 = v0.len();
            for i in 0..n4 {
                let l = [
                    T::wide4(simd, c0[i]),
                    T::wide4(simd, c1[i]),
                    T::wide4(simd, c2[i]),
                    T::wide4(simd, c3[i]),
                ];
                for (q, v) in [&mut v0[i], &mut v1[i], &mut v2[i]].into_iter().enumerate() {
                    let mut acc = load(v);
                    for a in 0..PANEL {
                        acc = simd.mul_add_f64x4(l[a], nx[a][q], acc);
                    }
                    store(acc, v);
                }
            }
            // The last rows % 4 rows: the portable kernel.
            let done = 4 * n4;
            let tail = [&c[0][done..], &c[1][done..], &c[2][done..], &c[3][done..]];
            super::panel_update(&tail, x, u, from + done, ld);
        }

        #[inline(always)]
        fn dots<T: Coeff>(
            self,
            c: &[&[T]; PANEL],
            u: &[Vec<f64>; 3],
            from: usize,
            ld: usize,
        ) -> [[f64; 3]; PANEL] {
            let simd = self.0;
            let rows = ld - from;
            let (u0, u1, u2) = (&u[0][from..ld], &u[1][from..ld], &u[2][from..ld]);
            let (v0, _) = u0.as_chunks::<4>();
            let (v1, _) = u1.as_chunks::<4>();
            let (v2, _) = u2.as_chunks::<4>();
            let cs = [
                c[0][..rows].as_chunks::<4>().0,
                c[1][..rows].as_chunks::<4>().0,
                c[2][..rows].as_chunks::<4>().0,
                c[3][..rows].as_chunks::<4>().0,
            ];
            let zero = f64x4(0.0, 0.0, 0.0, 0.0);
            let mut acc = [[zero; 3]; PANEL];
            for i in 0..v0.len() {
                let uu = [load(&v0[i]), load(&v1[i]), load(&v2[i])];
                for a in 0..PANEL {
                    let l = T::wide4(simd, cs[a][i]);
                    for q in 0..3 {
                        acc[a][q] = simd.mul_add_f64x4(l, uu[q], acc[a][q]);
                    }
                }
            }
            let mut out = [[0.0f64; 3]; PANEL];
            for a in 0..PANEL {
                for q in 0..3 {
                    let v = acc[a][q];
                    out[a][q] = (v.0 + v.1) + (v.2 + v.3);
                }
            }
            let done = 4 * v0.len();
            let tail = [&c[0][done..], &c[1][done..], &c[2][done..], &c[3][done..]];
            let rest = super::panel_dots(&tail, u, from + done, ld);
            for a in 0..PANEL {
                for q in 0..3 {
                    out[a][q] += rest[a][q];
                }
            }
            out
        }
    }
}

/// Columns per panel of the sweeps.
const PANEL: usize = 4;

/// `u_q[r] -= Σ_a c[a][r - from] · x[a][q]` for rows `from..ld`: the
/// forward sweep's update, four columns and four rows at a time.
#[inline(always)]
fn panel_update<T: Coeff>(
    c: &[&[T]; PANEL],
    x: &[[f64; 3]; PANEL],
    u: &mut [Vec<f64>; 3],
    from: usize,
    ld: usize,
) {
    let rows = ld - from;
    let [u0, u1, u2] = u;
    let (u0, u1, u2) = (&mut u0[from..ld], &mut u1[from..ld], &mut u2[from..ld]);
    let (ca, cb, cc, cd) = (&c[0][..rows], &c[1][..rows], &c[2][..rows], &c[3][..rows]);
    const R: usize = 4;
    let full = rows - rows % R;
    let chunks = u0[..full]
        .chunks_exact_mut(R)
        .zip(u1[..full].chunks_exact_mut(R))
        .zip(u2[..full].chunks_exact_mut(R))
        .zip(ca.chunks_exact(R).zip(cb.chunks_exact(R)))
        .zip(cc.chunks_exact(R).zip(cd.chunks_exact(R)));
    for ((((u0, u1), u2), (ca, cb)), (cc, cd)) in chunks {
        let mut l = [[0.0f64; R]; PANEL];
        for r in 0..R {
            l[0][r] = ca[r].wide();
            l[1][r] = cb[r].wide();
            l[2][r] = cc[r].wide();
            l[3][r] = cd[r].wide();
        }
        for (q, uq) in [u0, u1, u2].into_iter().enumerate() {
            let mut acc = [0.0f64; R];
            for r in 0..R {
                acc[r] = uq[r]
                    - (l[0][r] * x[0][q]
                        + l[1][r] * x[1][q]
                        + l[2][r] * x[2][q]
                        + l[3][r] * x[3][q]);
            }
            uq.copy_from_slice(&acc);
        }
    }
    for r in full..rows {
        let l = [ca[r].wide(), cb[r].wide(), cc[r].wide(), cd[r].wide()];
        for (q, uq) in [&mut *u0, &mut *u1, &mut *u2].into_iter().enumerate() {
            uq[r] -= l[0] * x[0][q] + l[1] * x[1][q] + l[2] * x[2][q] + l[3] * x[3][q];
        }
    }
}

/// `[a][q] = Σ_r c[a][r - from] · u_q[r]` over rows `from..ld`: the
/// backward sweep's dot products, four columns at once.
#[inline(always)]
fn panel_dots<T: Coeff>(
    c: &[&[T]; PANEL],
    u: &[Vec<f64>; 3],
    from: usize,
    ld: usize,
) -> [[f64; 3]; PANEL] {
    let rows = ld - from;
    let (u0, u1, u2) = (&u[0][from..ld], &u[1][from..ld], &u[2][from..ld]);
    let (ca, cb, cc, cd) = (&c[0][..rows], &c[1][..rows], &c[2][..rows], &c[3][..rows]);
    const R: usize = 4;
    let full = rows - rows % R;
    let mut acc = [[[0.0f64; R]; 3]; PANEL];
    let chunks = u0[..full]
        .chunks_exact(R)
        .zip(u1[..full].chunks_exact(R))
        .zip(u2[..full].chunks_exact(R))
        .zip(ca.chunks_exact(R).zip(cb.chunks_exact(R)))
        .zip(cc.chunks_exact(R).zip(cd.chunks_exact(R)));
    for ((((u0, u1), u2), (ca, cb)), (cc, cd)) in chunks {
        let uu = [u0, u1, u2];
        for (a, col) in [ca, cb, cc, cd].into_iter().enumerate() {
            for q in 0..3 {
                for r in 0..R {
                    acc[a][q][r] += col[r].wide() * uu[q][r];
                }
            }
        }
    }
    let mut out = [[0.0f64; 3]; PANEL];
    for a in 0..PANEL {
        for q in 0..3 {
            out[a][q] = acc[a][q].iter().sum();
        }
    }
    for r in full..rows {
        let l = [ca[r].wide(), cb[r].wide(), cc[r].wide(), cd[r].wide()];
        let uu = [u0[r], u1[r], u2[r]];
        for a in 0..PANEL {
            for q in 0..3 {
                out[a][q] += l[a] * uu[q];
            }
        }
    }
    out
}

/* The per-pose loop of eq. 11-20 compiled: forward transform (Newton, eq. 12-13), its
 * sensitivity L^+ (eq. 14) from the last step's factorisation, the inverse transform with a
 * finite M_c (eq. 4-6), the inverse Jacobians (eq. 9) and H = A^- L^+ + L^- (eq. 20).
 *
 * The same algorithm as redcal.estimation.transforms and redundancy, pose by pose: the same
 * start (given), the same Gauss-Newton step (constraints eliminated by the LU inverse of C_d,
 * the rest by Householder QR), the same stopping rule and failure masks. The model blocks come
 * from C function pointers with the signature void f(double *out, const double *in, void *user)
 * (symengine's LLVM Lambdify), in = (p, q_a, q_c, g), out = the blocks flattened row-major in
 * the order of mechanism.CORE and mechanism.PARAM.
 *
 * One source serves every size: the per-pose code is inlined into one loop per entry of
 * SIZES below, where the problem's sizes and form are compile-time constants (the small
 * LU and QR loops are then unrolled: measured 1.1-1.4x faster per pose on the built-ins), and
 * into a generic loop with run-time sizes for every other problem. Only n_g, the long
 * contiguous inner loops, stays a run-time size everywhere. Many poses are shared among
 * threads (rc_redundancy's ``threads``), each pose computed as in one thread.
 *
 * Also an online update's small dense steps (rc_gram: the normal equations of poses' whitened
 * rows; rc_dense: the estimate and covariance of one summary), whose dozen numpy calls cost
 * more than the pose's kernel call.
 *
 * Matrices are row-major; every inner loop runs over contiguous columns. Loaded by ctypes;
 * the Python module object only lets setuptools build and install the shared library. */
#include <Python.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define RCOND 1e-13  /* transforms.factor's rank threshold */
#define INL static inline __attribute__((always_inline))

typedef void (*rc_eval)(double *out, const double *in, void *user);

typedef struct {
    int n_p, n_a, n_c, n_s, n_fc, n_g;
    int ml;         /* form: 1 ml, 0 paper */
    int finite_mc;  /* a finite M_c: paper form weights the closure, then the inverse fit */
    int jacobians;  /* H and dx/dg too (Delta_q only otherwise) */
    int max_iter;
    double xtol, etol;
    rc_eval core, param;
    void *core_user, *param_user;
    const double *W;    /* (n_q, n_q) whitener of Sigma_as (ml) */
    const double *W_s;  /* (n_s, n_s) whitener of Sigma_s (paper) */
    const double *W_c;  /* (n_fc, n_fc) Cholesky factor of M_c, transposed */
    const double *E_c;  /* (m_c, n_k) eq. 14's constant right-hand side of the constraints */
    const double *E_r;  /* (m_r, n_k) and of the residuals; n_k = n_fc + n_s (n_s: lc_zero) */
    /* transforms.start's default start for a cold call: 1 the first-order map
     * (p, q_c) = x_0 + M (q_a - q_a0), 2 the constant x_0 = (p0, q_c0) */
    int start;
    const double *st_qa0, *st_x0, *st_M;  /* (n_a), (n_p + n_c), (n_p + n_c, n_a) */
    /* L_c = 0 whatever the pose (a serial chain's): eq. 14 is solved for L_s's columns only,
     * E_c and E_r hold only those (n_s of them) */
    int lc_zero;
} rc_spec;

/* the sizes and form of one problem: literals in a specialised loop, the spec's values in the
 * generic one */
typedef struct {
    int n_p, n_a, n_c, n_s, n_fc, ml, fmc;
    int lc0; /* the rows of [L_c; L_s] known to be zero, first: n_fc with lc_zero, else 0 */
} rc_dims;

#define N_Q(d) ((d).n_a + (d).n_s)
#define N_X(d) ((d).n_p + (d).n_c + ((d).ml ? (d).n_a : 0))
#define N_K(d) ((d).n_fc + (d).n_s)
#define KK(d) (N_K(d) - (d).lc0) /* the rows of [L_c; L_s] that eq. 14 and 20 take */
/* the forward form's constraint and residual rows (forward_linearise) */
#define M_C(d) ((d).ml || !(d).fmc ? (d).n_fc : 0)
#define M_R(d) ((d).ml ? N_Q(d) : ((d).fmc ? (d).n_fc : 0) + (d).n_s)

/* dense helpers ---------------------------------------------------------------------- */
/* no NaN or infinity in a (n): on the exponent bits, a loop the compiler vectorises */
INL int all_finite(const double *a, int n) {
    const uint64_t e = 0x7ff0000000000000u;
    uint64_t bad = 0;
    for (int i = 0; i < n; i++) {
        uint64_t b;
        memcpy(&b, a + i, sizeof b);
        bad |= (b & e) == e;
    }
    return !bad;
}

/* C (m, n) = A (m, l) B (l, n), or C += A B with acc */
INL void mul(int m, int l, int n, const double *A, int lda, const double *B, int ldb, double *C,
             int ldc, int acc) {
    for (int i = 0; i < m; i++) {
        double *c = C + (size_t)i * ldc;
        if (!acc) memset(c, 0, sizeof(double) * n);
        for (int k = 0; k < l; k++) {
            double a = A[(size_t)i * lda + k];
            if (a == 0.0) continue;
            const double *b = B + (size_t)k * ldb;
            for (int j = 0; j < n; j++) c[j] += a * b[j];
        }
    }
}

/* LU with partial pivoting of A (n, n) into lu; 0 where a pivot is exactly zero (singular,
 * as numpy's inverse decides) */
INL int lu_factor(int n, const double *A, int lda, double *lu, int *piv) {
    for (int i = 0; i < n; i++) memcpy(lu + (size_t)i * n, A + (size_t)i * lda, sizeof(double) * n);
    for (int k = 0; k < n; k++) {
        int p = k;
        double best = fabs(lu[(size_t)k * n + k]);
        for (int i = k + 1; i < n; i++) {
            double v = fabs(lu[(size_t)i * n + k]);
            if (v > best) best = v, p = i;
        }
        if (best == 0.0) return 0;
        piv[k] = p;
        if (p != k)
            for (int j = 0; j < n; j++) {
                double t = lu[(size_t)k * n + j];
                lu[(size_t)k * n + j] = lu[(size_t)p * n + j];
                lu[(size_t)p * n + j] = t;
            }
        double d = lu[(size_t)k * n + k];
        for (int i = k + 1; i < n; i++) {
            double f = lu[(size_t)i * n + k] /= d;
            if (f == 0.0) continue;
            for (int j = k + 1; j < n; j++) lu[(size_t)i * n + j] -= f * lu[(size_t)k * n + j];
        }
    }
    return 1;
}

/* X (n, k) = s A^-1 B for B (n, k) (ldb), from lu_factor; s = 1 or -1 */
INL void lu_solve(int n, const double *lu, const int *piv, const double *B, int ldb, int k,
                  double s, double *X) {
    for (int i = 0; i < n; i++) {
        double *x = X + (size_t)i * k;
        const double *b = B + (size_t)i * ldb;
        for (int c = 0; c < k; c++) x[c] = s * b[c];
    }
    for (int i = 0; i < n; i++)
        if (piv[i] != i)
            for (int c = 0; c < k; c++) {
                double t = X[(size_t)i * k + c];
                X[(size_t)i * k + c] = X[(size_t)piv[i] * k + c];
                X[(size_t)piv[i] * k + c] = t;
            }
    for (int i = 1; i < n; i++) {
        double *x = X + (size_t)i * k;
        for (int l = 0; l < i; l++) {
            double f = lu[(size_t)i * n + l];
            if (f == 0.0) continue;
            const double *y = X + (size_t)l * k;
            for (int c = 0; c < k; c++) x[c] -= f * y[c];
        }
    }
    for (int i = n - 1; i >= 0; i--) {
        double *x = X + (size_t)i * k;
        for (int l = i + 1; l < n; l++) {
            double f = lu[(size_t)i * n + l];
            if (f == 0.0) continue;
            const double *y = X + (size_t)l * k;
            for (int c = 0; c < k; c++) x[c] -= f * y[c];
        }
        double d = 1.0 / lu[(size_t)i * n + i];
        for (int c = 0; c < k; c++) x[c] *= d;
    }
}

/* Householder QR of A (m, n), m >= n, in place: R in the upper triangle, the reflectors
 * v (v_j = 1 implied) below it with their tau; row-wise updates (contiguous columns), d holds
 * n doubles. Returns 0 when the column rank is below full (|R_jj| <= rcond max |R_ii|), as
 * transforms.factor decides. */
INL int qr(int m, int n, double *A, double *tau, double rcond, double *d) {
    for (int j = 0; j < n; j++) {
        double norm2 = 0.0;
        for (int i = j + 1; i < m; i++) norm2 += A[(size_t)i * n + j] * A[(size_t)i * n + j];
        double a = A[(size_t)j * n + j];
        if (norm2 == 0.0) {
            tau[j] = 0.0;
            continue;
        }
        double beta = -copysign(sqrt(a * a + norm2), a);
        tau[j] = (beta - a) / beta;
        double s = 1.0 / (a - beta);
        for (int i = j + 1; i < m; i++) A[(size_t)i * n + j] *= s;
        A[(size_t)j * n + j] = beta;
        /* apply I - tau v v^T to the columns right of j: d = tau v^T A[:, j+1:] */
        int w = n - j - 1;
        if (!w) continue;
        double *row = A + (size_t)j * n + j + 1;
        memcpy(d, row, sizeof(double) * w);
        for (int i = j + 1; i < m; i++) {
            double v = A[(size_t)i * n + j];
            const double *r = A + (size_t)i * n + j + 1;
            for (int c = 0; c < w; c++) d[c] += v * r[c];
        }
        for (int c = 0; c < w; c++) d[c] *= tau[j];
        for (int c = 0; c < w; c++) row[c] -= d[c];
        for (int i = j + 1; i < m; i++) {
            double v = A[(size_t)i * n + j];
            double *r = A + (size_t)i * n + j + 1;
            for (int c = 0; c < w; c++) r[c] -= v * d[c];
        }
    }
    double lo = INFINITY, hi = 0.0;
    for (int j = 0; j < n; j++) {
        double v = fabs(A[(size_t)j * n + j]);
        if (v < lo) lo = v;
        if (v > hi) hi = v;
    }
    return n == 0 || lo > rcond * hi;
}

/* X (n, k) = -R^-1 (Q^T Y)[:n] for the QR above; Y (m, k) is overwritten with Q^T Y; d holds
 * k doubles */
INL void qr_solve(int m, int n, const double *A, const double *tau, double *Y, int k, double *X,
                  double *d) {
    for (int j = 0; j < n; j++) {
        if (tau[j] == 0.0) continue;
        double *yj = Y + (size_t)j * k;
        memcpy(d, yj, sizeof(double) * k);
        for (int i = j + 1; i < m; i++) {
            double v = A[(size_t)i * n + j];
            const double *y = Y + (size_t)i * k;
            for (int c = 0; c < k; c++) d[c] += v * y[c];
        }
        for (int c = 0; c < k; c++) d[c] *= tau[j];
        for (int c = 0; c < k; c++) yj[c] -= d[c];
        for (int i = j + 1; i < m; i++) {
            double v = A[(size_t)i * n + j];
            double *y = Y + (size_t)i * k;
            for (int c = 0; c < k; c++) y[c] -= v * d[c];
        }
    }
    for (int i = n - 1; i >= 0; i--) {
        double *x = X + (size_t)i * k;
        for (int c = 0; c < k; c++) x[c] = -Y[(size_t)i * k + c];
        for (int l = i + 1; l < n; l++) {
            double f = A[(size_t)i * n + l];
            for (int c = 0; c < k; c++) x[c] -= f * X[(size_t)l * k + c];
        }
        double dd = A[(size_t)i * n + i];
        for (int c = 0; c < k; c++) x[c] /= dd;
    }
}

/* the factorisation of min ||r + J dx|| s.t. c + C dx = 0 (transforms.Factor) for m_c
 * constraints, m_r residuals and n unknowns --------------------------------------------- */
typedef struct {
    int ok;
    double *LU, *B, *J_d, *A, *tau;  /* C_d's LU; A: the reduced Jacobian's QR */
    double *lu, *t1;                 /* scratch */
    int *piv;
} rc_factor;

INL int factor(rc_factor *f, int m_c, int m_r, int n, const double *C, const double *J) {
    int n_i = n - m_c;
    f->ok = 0;
    if (m_c) {
        if (!all_finite(C, m_c * n)) return 0;
        if (!lu_factor(m_c, C, n, f->LU, f->piv)) return 0;
        lu_solve(m_c, f->LU, f->piv, C + m_c, n, n_i, -1.0, f->B); /* B = -C_d^-1 C_i */
        if (n_i == 0) return f->ok = 1;
        for (int i = 0; i < m_r; i++) {
            memcpy(f->J_d + (size_t)i * m_c, J + (size_t)i * n, sizeof(double) * m_c);
            memcpy(f->A + (size_t)i * n_i, J + (size_t)i * n + m_c, sizeof(double) * n_i);
        }
        mul(m_r, m_c, n_i, f->J_d, m_c, f->B, n_i, f->A, n_i, 1);
    } else {
        memcpy(f->A, J, sizeof(double) * m_r * n);
    }
    if (!all_finite(f->A, m_r * n_i)) return 0;
    return f->ok = qr(m_r, n_i, f->A, f->tau, RCOND, f->lu);
}

/* dx (n, k) for c (m_c, k), r (m_r, k), with factor's sizes; 0 (and dx = 0) where the
 * factorisation or the right-hand sides are not regular (``finite``: they are known to be
 * finite, e.g. eq. 14's constants). r is overwritten. */
INL int solve(const rc_factor *f, int m_c, int m_r, int n, const double *c, double *r, int k,
              double *dx, int finite) {
    int n_i = n - m_c;
    if (!f->ok || (!finite && ((m_c && !all_finite(c, m_c * k)) || !all_finite(r, m_r * k)))) {
        memset(dx, 0, sizeof(double) * n * k);
        return 0;
    }
    if (m_c) {
        double *a = f->t1;
        lu_solve(m_c, f->LU, f->piv, c, k, k, -1.0, a); /* a = -C_d^-1 c */
        if (n_i == 0) {
            memcpy(dx, a, sizeof(double) * (size_t)m_c * k);
            return 1;
        }
        mul(m_r, m_c, k, f->J_d, m_c, a, k, r, k, 1); /* r + J_d a */
        double *dx_i = dx + (size_t)m_c * k;
        qr_solve(m_r, n_i, f->A, f->tau, r, k, dx_i, f->lu);
        memcpy(dx, a, sizeof(double) * (size_t)m_c * k);
        mul(m_c, n_i, k, f->B, n_i, dx_i, k, dx, k, 1);
    } else {
        qr_solve(m_r, n_i, f->A, f->tau, r, k, dx, f->lu);
    }
    return 1;
}

/* workspace --------------------------------------------------------------------------- */
typedef struct {
    double *in, *core, *param, *C, *J, *c, *r, *dx, *e, *xi, *G, *Ls, *d, *rhs, *WB;
    rc_factor f, g; /* forward's last factorisation; eq. 9 / inverse Newton's */
    double *mem;
    int *ipiv, *idx, *cnt;
} rc_work;

static double *take(double **p, size_t n) {
    double *out = *p;
    *p += n;
    return out;
}

static void factor_alloc(rc_factor *f, double **p, int m, int n) {
    size_t mn = (size_t)m * n, nn = (size_t)n * n;
    f->LU = take(p, nn);
    f->B = take(p, nn);
    f->J_d = take(p, mn);
    f->A = take(p, mn);
    f->tau = take(p, n);
    f->lu = take(p, nn);
    f->t1 = take(p, mn + nn);
}

static int work_alloc(rc_work *w, const rc_spec *s) {
    int n_p = s->n_p, n_a = s->n_a, n_c = s->n_c, n_s = s->n_s, n_fc = s->n_fc, n_g = s->n_g;
    int n_q = n_a + n_s, n_x = n_p + n_c + (s->ml ? n_a : 0);
    size_t n_in = (size_t)n_p + n_a + n_c + n_g;
    size_t n_core = (size_t)n_fc + n_s + (size_t)n_fc * (n_p + n_a + n_c) + (size_t)n_s * n_p;
    size_t n_param = (size_t)(n_fc + n_s) * n_g;
    /* one size that bounds both dimensions of every matrix met (n_g is never one: the
     * parameter blocks have their own buffer), so that the workspace is small (a few kB,
     * malloc's heap, not a fresh mapping per call: a one-pose call pays for that) */
    int dims[] = {n_fc, n_s, n_q, n_x, n_fc + n_s, n_p, n_a + n_c};
    int m = 1;
    for (size_t i = 0; i < sizeof dims / sizeof dims[0]; i++)
        if (dims[i] + 1 > m) m = dims[i] + 1;
    size_t mm = (size_t)m * m, per_factor = 8 * mm + (size_t)m;
    size_t total = n_in + n_core + n_param + 14 * mm + 2 * (size_t)m + 2 * per_factor;
    w->mem = malloc(sizeof(double) * total);
    w->ipiv = malloc(sizeof(int) * (3 * (size_t)m + (size_t)(n_fc + n_s) * n_g));
    if (!w->mem || !w->ipiv) return 0;
    w->cnt = w->ipiv + 2 * m;
    w->idx = w->cnt + m;
    double *p = w->mem;
    w->in = take(&p, n_in);
    w->core = take(&p, n_core);
    w->param = take(&p, n_param);
    w->C = take(&p, mm);
    w->J = take(&p, mm);
    w->c = take(&p, mm);
    w->r = take(&p, mm);
    w->dx = take(&p, mm);
    w->e = take(&p, m);
    w->xi = take(&p, m);
    w->G = take(&p, mm);
    w->Ls = take(&p, mm);
    w->d = take(&p, mm);
    w->rhs = take(&p, mm);
    w->WB = take(&p, mm);
    factor_alloc(&w->f, &p, m, m);
    factor_alloc(&w->g, &p, m, m);
    w->f.piv = w->ipiv;
    w->g.piv = w->ipiv + m;
    return 1;
}

/* block offsets in the core output */
#define F_C(d, w) ((w)->core)
#define F_S(d, w) ((w)->core + (d).n_fc)
#define A_C(d, w) (F_S(d, w) + (d).n_s)
#define B_A(d, w) (A_C(d, w) + (d).n_fc * (d).n_p)
#define B_C(d, w) (B_A(d, w) + (d).n_fc * (d).n_a)
#define A_S(d, w) (B_C(d, w) + (d).n_fc * (d).n_c)

INL void eval_core(const rc_spec *s, rc_work *w) { s->core(w->core, w->in, s->core_user); }
INL void eval_param(const rc_spec *s, rc_work *w) { s->param(w->param, w->in, s->param_user); }

/* in = (p, q_a, q_c, g) from a state x of the forward form */
INL void forward_input(const rc_dims d, rc_work *w, const double *x, const double *q_a) {
    int n_p = d.n_p, n_a = d.n_a, n_c = d.n_c;
    memcpy(w->in, x, sizeof(double) * n_p);
    memcpy(w->in + n_p, d.ml ? x + n_p + n_c : q_a, sizeof(double) * n_a);
    memcpy(w->in + n_p + n_a, x + n_p, sizeof(double) * n_c);
}

/* the forward form's linearisation (transforms._forward_parts): c (M_C), C (M_C, n_x),
 * r (M_R), J (M_R, n_x) */
INL void forward_linearise(const rc_spec *s, const rc_dims d, rc_work *w, const double *q) {
    int n_p = d.n_p, n_a = d.n_a, n_c = d.n_c, n_s = d.n_s, n_fc = d.n_fc;
    int n_x = N_X(d), n_q = N_Q(d);
    const double *f_c = F_C(d, w), *f_s = F_S(d, w), *A_c = A_C(d, w), *B_a = B_A(d, w),
                 *B_c = B_C(d, w), *A_s = A_S(d, w);
    double *C = w->C, *J = w->J;
    /* C = [A_c | B_c | B_a (ml)] */
    for (int i = 0; i < n_fc; i++) {
        double *row = C + (size_t)i * n_x;
        memcpy(row, A_c + (size_t)i * n_p, sizeof(double) * n_p);
        memcpy(row + n_p, B_c + (size_t)i * n_c, sizeof(double) * n_c);
        if (d.ml) memcpy(row + n_p + n_c, B_a + (size_t)i * n_a, sizeof(double) * n_a);
    }
    if (d.ml) {
        /* r = W [q_a' - q_a; f_s - q_s];  J = W [[0, 0, I], [A_s, 0, 0]] */
        double *ev = w->e;
        const double *qa_fit = w->in + n_p;
        for (int i = 0; i < n_a; i++) ev[i] = qa_fit[i] - q[i];
        for (int i = 0; i < n_s; i++) ev[n_a + i] = f_s[i] - q[n_a + i];
        mul(n_q, n_q, 1, s->W, n_q, ev, 1, w->r, 1, 0);
        for (int i = 0; i < n_q; i++) {
            double *row = J + (size_t)i * n_x;
            memset(row + n_p, 0, sizeof(double) * n_c);
            memcpy(row + n_p + n_c, s->W + (size_t)i * n_q, sizeof(double) * n_a);
        }
        mul(n_q, n_s, n_p, s->W + n_a, n_q, A_s, n_p, J, n_x, 0);
        memcpy(w->c, f_c, sizeof(double) * n_fc);
        return;
    }
    /* paper: r_s = W_s (f_s - q_s), J_s = [W_s A_s | 0] below W_c's rows when M_c is finite */
    int off = d.fmc ? n_fc : 0;
    double *ev = w->e;
    for (int i = 0; i < n_s; i++) ev[i] = f_s[i] - q[n_a + i];
    mul(n_s, n_s, 1, s->W_s, n_s, ev, 1, w->r + off, 1, 0);
    for (int i = 0; i < n_s; i++) memset(J + (size_t)(off + i) * n_x + n_p, 0, sizeof(double) * n_c);
    mul(n_s, n_s, n_p, s->W_s, n_s, A_s, n_p, J + (size_t)off * n_x, n_x, 0);
    if (!d.fmc) {
        memcpy(w->c, f_c, sizeof(double) * n_fc);
        return;
    }
    mul(n_fc, n_fc, 1, s->W_c, n_fc, f_c, 1, w->r, 1, 0);
    mul(n_fc, n_fc, n_x, s->W_c, n_fc, C, n_x, J, n_x, 0);
}

/* the inverse transform's linearisation at (p, q_a, q_c) in w->in: r = W_c f_c,
 * J = W_c [B_a | B_c] */
INL void inverse_linearise(const rc_spec *s, const rc_dims d, rc_work *w) {
    int n_a = d.n_a, n_c = d.n_c, n_fc = d.n_fc, n = n_a + n_c;
    for (int i = 0; i < n_fc; i++) {
        memcpy(w->WB + (size_t)i * n, B_A(d, w) + (size_t)i * n_a, sizeof(double) * n_a);
        memcpy(w->WB + (size_t)i * n + n_a, B_C(d, w) + (size_t)i * n_c, sizeof(double) * n_c);
    }
    mul(n_fc, n_fc, 1, s->W_c, n_fc, F_C(d, w), 1, w->r, 1, 0);
    mul(n_fc, n_fc, n, s->W_c, n_fc, w->WB, n, w->J, n, 0);
}

/* Gauss-Newton (transforms._newton) on one pose; x (n) updated in place: the forward
 * transform, or with ``inverse`` the inverse one (M_c finite). Leaves the last factorisation
 * in *f and the blocks of the last linearisation in w->core. Returns converged; *iters the
 * iterations. */
INL int newton(const rc_spec *s, const rc_dims d, rc_work *w, rc_factor *f, int inverse,
               double *x, int n, const double *q, int *iters) {
    int m_c = inverse ? 0 : M_C(d), m_r = inverse ? d.n_fc : M_R(d);
    double previous = 0.0;
    int done = 0, it;
    for (it = 0; it < s->max_iter; it++) {
        if (inverse) {
            memcpy(w->in + d.n_p, x, sizeof(double) * (d.n_a + d.n_c));
            eval_core(s, w);
            inverse_linearise(s, d, w);
        } else {
            forward_input(d, w, x, q);
            eval_core(s, w);
            forward_linearise(s, d, w, q);
        }
        factor(f, m_c, m_r, n, w->C, w->J);
        int ok = solve(f, m_c, m_r, n, w->c, w->r, 1, w->dx, 0);
        if (ok && !all_finite(w->dx, n)) ok = 0, memset(w->dx, 0, sizeof(double) * n);
        double step = 0.0; /* NaN wins, as in numpy's max */
        for (int i = 0; i < n; i++) {
            double v = fabs(w->dx[i]) / (1.0 + fabs(x[i]));
            if (isnan(v)) {
                step = v;
                break;
            }
            if (v > step) step = v;
        }
        double ratio = it == 0 ? 1.0 : step / previous;
        double left = step * (ratio > 1.0 ? 1.0 : ratio);
        int small = step <= s->xtol || left <= s->etol;
        for (int i = 0; i < n; i++) x[i] += w->dx[i];
        previous = step;
        if (small && ok) done = 1;
        if (!(!small && ok)) {
            it++;
            break;
        }
    }
    *iters = it;
    return done && all_finite(x, n);
}

/* Z = (W_c [B_a | B_c])^-1 W_c (n_a + n_c, n_fc) into w->d, from the blocks in w->core
 * (W_c = I where M_c is infinite; the least-squares inverse where n_fc > n_a + n_c, as
 * transforms.lstsq solves it). Its rows of q_a give eq. 9's inverse Jacobians:
 * A_c^- = -Z_a A_c and L_c^- = -Z_a L_c (transforms.inverse_jacobians), formed in pose(). */
INL int inverse_map(const rc_spec *s, const rc_dims d, rc_work *w) {
    int n_a = d.n_a, n_c = d.n_c, n_fc = d.n_fc, n = n_a + n_c;
    double *WB = w->WB, *rhs = w->rhs;
    for (int i = 0; i < n_fc; i++) {
        memcpy(WB + (size_t)i * n, B_A(d, w) + (size_t)i * n_a, sizeof(double) * n_a);
        memcpy(WB + (size_t)i * n + n_a, B_C(d, w) + (size_t)i * n_c, sizeof(double) * n_c);
    }
    if (d.fmc) {
        mul(n_fc, n_fc, n, s->W_c, n_fc, WB, n, w->J, n, 0);
        WB = w->J;
        memcpy(rhs, s->W_c, sizeof(double) * n_fc * n_fc);
    } else {
        memset(rhs, 0, sizeof(double) * n_fc * n_fc);
        for (int i = 0; i < n_fc; i++) rhs[i * n_fc + i] = 1.0;
    }
    rc_factor *g = &w->g;
    if (n_fc == n) {
        /* square: the LU inverse (transforms._solve) */
        if (!all_finite(WB, n * n) || !lu_factor(n, WB, n, g->LU, g->piv)) return 0;
        lu_solve(n, g->LU, g->piv, rhs, n_fc, n_fc, 1.0, w->d);
        return all_finite(w->d, n * n_fc);
    }
    /* least squares: min ||WB Z - rhs|| = solve(r = -rhs) */
    for (int i = 0; i < n_fc * n_fc; i++) rhs[i] = -rhs[i];
    if (!factor(g, 0, n_fc, n, NULL, WB)) return 0;
    return solve(g, 0, n_fc, n, NULL, rhs, n_fc, w->d, 1);
}

/* The non-zeros of the parameter blocks P = [L_c; L_s] (l, n), row by row: 10-15% of their
 * entries. cnt[k] column indices of row k in idx[k n:], listed without a branch. */
INL void nonzeros(int l, int n, const double *B, int *idx, int *cnt) {
    for (int k = 0; k < l; k++) {
        const double *b = B + (size_t)k * n;
        int *ix = idx + (size_t)k * n, nnz = 0;
        for (int j = 0; j < n; j++) {
            ix[nnz] = j;
            nnz += b[j] != 0.0;
        }
        cnt[k] = nnz;
    }
}

/* C (m, n) += A (m, l) B (l, n) over B's non-zeros (nonzeros): a sparse row of B by its
 * columns, a dense one (a chain's L_s) along C's contiguous rows */
INL void mul_sparse(int m, int l, int n, const double *A, const double *B, double *C,
                    const int *idx, const int *cnt) {
    for (int k = 0; k < l; k++) {
        const double *b = B + (size_t)k * n;
        if (2 * cnt[k] > n) {
            for (int i = 0; i < m; i++) {
                double a = A[(size_t)i * l + k], *c = C + (size_t)i * n;
                if (a != 0.0)
                    for (int j = 0; j < n; j++) c[j] += a * b[j];
            }
            continue;
        }
        const int *ix = idx + (size_t)k * n;
        for (int t = 0; t < cnt[k]; t++) {
            int j = ix[t];
            double v = b[j];
            for (int i = 0; i < m; i++) C[(size_t)i * n + j] += A[(size_t)i * l + k] * v;
        }
    }
}

/* one pose of redundancy.redundancy; returns converged, sets *fwd_ok and *iters */
INL int pose(const rc_spec *s, const rc_dims d, rc_work *w, const double *q, const double *g,
             double *x, double *dq, double *h, double *H, double *dx_dg, int *fwd_ok,
             int *iters) {
    int n_p = d.n_p, n_a = d.n_a, n_c = d.n_c, n_s = d.n_s, n_fc = d.n_fc, n_g = s->n_g;
    int n_x = N_X(d), n_q = N_Q(d), kk = KK(d), lc0 = d.lc0;
    const double *P = w->param + (size_t)lc0 * n_g; /* the rows of [L_c; L_s] eq. 14 takes */
    memcpy(w->in + n_p + n_a + n_c, g, sizeof(double) * n_g);
    int conv = newton(s, d, w, &w->f, 0, x, n_x, q, iters);
    /* the blocks at the solution */
    forward_input(d, w, x, q);
    eval_core(s, w);
    if (s->jacobians) {
        eval_param(s, w);
        /* eq. 14: dx/dg = solve(E_c, E_r) [L_c; L_s] with the last step's factorisation */
        memcpy(w->rhs, s->E_r, sizeof(double) * M_R(d) * kk);
        int ok = solve(&w->f, M_C(d), M_R(d), n_x, s->E_c, w->rhs, kk, w->G, 1);
        memset(dx_dg, 0, sizeof(double) * n_x * n_g);
        nonzeros(kk, n_g, P, w->idx, w->cnt);
        mul_sparse(n_x, kk, n_g, w->G, P, dx_dg, w->idx, w->cnt);
        conv &= ok;
    }
    *fwd_ok = conv;
    const double *qa_h = d.ml ? x + n_p + n_c : q;
    if (!d.fmc) {
        double scale = 0.0;
        for (int i = 0; i < n_x; i++)
            if (fabs(x[i]) > scale) scale = fabs(x[i]);
        scale = 1e-8 * (1.0 + scale);
        const double *f_c = F_C(d, w);
        for (int i = 0; i < n_fc; i++)
            if (!(fabs(f_c[i]) <= scale)) conv = 0;
        if (s->jacobians && !inverse_map(s, d, w)) conv = 0;
    } else {
        /* the inverse transform from the fitted (q_a', q_c) (redundancy: M_c given) */
        double *xi = w->xi;
        memcpy(xi, qa_h, sizeof(double) * n_a);
        memcpy(xi + n_a, x + n_p, sizeof(double) * n_c);
        int it_inv;
        memcpy(w->in, x, sizeof(double) * n_p);
        int ok = newton(s, d, w, &w->g, 1, xi, n_a + n_c, q, &it_inv);
        if (s->jacobians) {
            /* blocks of the last linearisation, L_c and L_s at the solution */
            memcpy(w->in + n_p, xi, sizeof(double) * (n_a + n_c));
            eval_param(s, w);
            ok &= inverse_map(s, d, w);
            nonzeros(kk, n_g, P, w->idx, w->cnt);
        }
        conv &= ok;
        qa_h = xi;
    }
    /* eq. 15-16 */
    const double *f_s = F_S(d, w);
    for (int i = 0; i < n_a; i++) h[i] = qa_h[i];
    for (int i = 0; i < n_s; i++) h[n_a + i] = f_s[i];
    for (int i = 0; i < n_q; i++) dq[i] = h[i] - q[i];
    if (!s->jacobians) return conv;
    /* eq. 20: H = [A_c^-; A_s] L^+ + [L_c^-; L_s] = T G P + N P for P = [L_c; L_s] (its
     * rows from lc0), T = [-Z_a A_c; A_s] (n_q, n_p), N = [-Z_a, 0; 0, I] (n_q, kk). With M_c
     * infinite P is the same at both places, so H = (N + T G_p) P: one product with the
     * sparse P. */
    double *T = w->c, *N = w->Ls;
    const double *Z = w->d, *A_c = A_C(d, w);
    for (int i = 0; i < n_a; i++) {
        double *t = T + (size_t)i * n_p;
        memset(t, 0, sizeof(double) * n_p);
        for (int l = 0; l < n_fc; l++) {
            double z = -Z[(size_t)i * n_fc + l];
            for (int j = 0; j < n_p; j++) t[j] += z * A_c[(size_t)l * n_p + j];
        }
    }
    memcpy(T + (size_t)n_a * n_p, A_S(d, w), sizeof(double) * n_s * n_p);
    memset(N, 0, sizeof(double) * n_q * kk);
    for (int i = 0; i < n_a; i++)
        for (int l = lc0; l < n_fc; l++) N[(size_t)i * kk + l - lc0] = -Z[(size_t)i * n_fc + l];
    for (int i = 0; i < n_s; i++) N[(size_t)(n_a + i) * kk + n_fc + i - lc0] = 1.0;
    memset(H, 0, sizeof(double) * n_q * n_g);
    if (!d.fmc) {
        mul(n_q, n_p, kk, T, n_p, w->G, kk, N, kk, 1);
        mul_sparse(n_q, kk, n_g, N, P, H, w->idx, w->cnt);
    } else {
        mul_sparse(n_q, kk, n_g, N, P, H, w->idx, w->cnt);
        mul(n_q, n_p, n_g, T, n_p, dx_dg, n_g, H, n_g, 1);
    }
    if (!all_finite(H, n_q * n_g)) conv = 0;
    return conv;
}

/* the default start of a cold call (transforms.start), and q_a' = q_a for the ml form */
INL void cold_start(const rc_spec *s, const rc_dims d, const double *q, double *x) {
    int n = d.n_p + d.n_c, n_a = d.n_a;
    memcpy(x, s->st_x0, sizeof(double) * n);
    if (s->start == 1)
        for (int i = 0; i < n; i++) {
            const double *M = s->st_M + (size_t)i * n_a;
            double acc = 0.0;
            for (int j = 0; j < n_a; j++) acc += (q[j] - s->st_qa0[j]) * M[j];
            x[i] += acc;
        }
    if (d.ml) memcpy(x + n, q, sizeof(double) * n_a);
}

/* poses k0 <= k < k1 of K (see rc_redundancy) with the sizes and form d */
INL void poses(const rc_spec *s, const rc_dims d, rc_work *w, long K, long k0, long k1,
               const double *q, const double *g, long g_stride, double *x, int cold,
               double *out, long *flags) {
    int n_q = N_Q(d), n_x = N_X(d), n_g = s->n_g;
    double *dq = out, *h = dq + K * n_q, *H = h + K * n_q, *dx_dg = H + K * n_q * n_g;
    for (long k = k0; k < k1; k++) {
        int f_ok, it;
        if (cold) cold_start(s, d, q + k * n_q, x + k * n_x);
        flags[K + k] =
            pose(s, d, w, q + k * n_q, g + k * g_stride, x + k * n_x, dq + k * n_q, h + k * n_q,
                 s->jacobians ? H + k * n_q * n_g : NULL,
                 s->jacobians ? dx_dg + k * n_x * n_g : NULL, &f_ok, &it);
        flags[k] = f_ok;
        flags[2 * K + k] = it;
    }
}

typedef void (*rc_loop)(const rc_spec *, rc_work *, long, long, long, const double *,
                        const double *, long, double *, int, double *, long *);

static void poses_any(const rc_spec *s, rc_work *w, long K, long k0, long k1, const double *q,
                      const double *g, long g_stride, double *x, int cold, double *out,
                      long *flags) {
    const rc_dims d = {s->n_p, s->n_a, s->n_c, s->n_s, s->n_fc,
                       s->ml,  s->finite_mc, s->lc_zero ? s->n_fc : 0};
    poses(s, d, w, K, k0, k1, q, g, g_stride, x, cold, out, flags);
}

/* The sizes (n_p, n_a, n_c, n_s, n_fc) and zero rows lc0 given a loop of their own, in both
 * forms with M_c infinite: the built-in mechanisms (tetra2dof, planar2r, hexapod and ur5dh,
 * tripod, fivebar, delta) and serial arms (L_c = 0) of 6 and 7 joints measured at one point
 * or by the tip pose. */
#define SIZES(X)          \
    X(6, 2, 2, 3, 8, 0)   \
    X(2, 2, 0, 2, 2, 0)   \
    X(6, 6, 0, 3, 6, 0)   \
    X(6, 3, 0, 3, 6, 0)   \
    X(2, 2, 2, 2, 4, 0)   \
    X(3, 3, 0, 3, 3, 0)   \
    X(6, 6, 0, 3, 6, 6)   \
    X(7, 7, 0, 3, 7, 7)   \
    X(6, 6, 0, 6, 6, 6)   \
    X(7, 7, 0, 6, 7, 7)

#define LOOP(P, A, C, S, FC, L0, ML)                                                          \
    static void poses_##P##_##A##_##C##_##S##_##FC##_##L0##_##ML(                            \
        const rc_spec *s, rc_work *w, long K, long k0, long k1, const double *q,             \
        const double *g, long g_stride, double *x, int cold, double *out, long *flags) {     \
        const rc_dims d = {P, A, C, S, FC, ML, 0, L0};                                       \
        poses(s, d, w, K, k0, k1, q, g, g_stride, x, cold, out, flags);                      \
    }
#define LOOPS(P, A, C, S, FC, L0) LOOP(P, A, C, S, FC, L0, 1) LOOP(P, A, C, S, FC, L0, 0)
SIZES(LOOPS)

static const struct {
    int n_p, n_a, n_c, n_s, n_fc, lc0, ml;
    rc_loop loop;
} special[] = {
#define ENTRY(P, A, C, S, FC, L0, ML) \
    {P, A, C, S, FC, L0, ML, poses_##P##_##A##_##C##_##S##_##FC##_##L0##_##ML},
#define ENTRIES(P, A, C, S, FC, L0) ENTRY(P, A, C, S, FC, L0, 1) ENTRY(P, A, C, S, FC, L0, 0)
    SIZES(ENTRIES)};

static rc_loop loop_for(const rc_spec *s) {
    if (!s->finite_mc)
        for (size_t i = 0; i < sizeof special / sizeof special[0]; i++)
            if (special[i].n_p == s->n_p && special[i].n_a == s->n_a && special[i].n_c == s->n_c &&
                special[i].n_s == s->n_s && special[i].n_fc == s->n_fc && special[i].ml == s->ml &&
                special[i].lc0 == (s->lc_zero ? s->n_fc : 0))
                return special[i].loop;
    return poses_any;
}

/* 1 where K poses of this spec run in a loop with its sizes as constants (for tests) */
int rc_specialised(const rc_spec *s) { return loop_for(s) != poses_any; }

/* one thread's share of the poses, with its own workspace */
typedef struct {
    rc_loop loop;
    const rc_spec *s;
    long K, k0, k1;
    const double *q, *g;
    long g_stride;
    double *x, *out;
    int cold, status;
    long *flags;
} rc_share;

static void *run_share(void *arg) {
    rc_share *j = (rc_share *)arg;
    rc_work w = {0};
    j->status = work_alloc(&w, j->s) ? 0 : -1;
    if (!j->status)
        j->loop(j->s, &w, j->K, j->k0, j->k1, j->q, j->g, j->g_stride, j->x, j->cold, j->out,
                j->flags);
    free(w.mem);
    free(w.ipiv);
    return NULL;
}

#define MAX_THREADS 64

/* the poses split into ``threads`` contiguous shares, each run by a thread of its own (the
 * first by the caller's): every pose is computed as in one thread, only elsewhere */
static int run(rc_loop loop, const rc_spec *s, long K, const double *q, const double *g,
               long g_stride, double *x, int cold, double *out, long *flags, int threads) {
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > K) threads = (int)K;
    if (threads < 1) threads = 1;
    rc_share share[MAX_THREADS];
    pthread_t tid[MAX_THREADS];
    int started[MAX_THREADS] = {0};
    for (int t = 0; t < threads; t++) {
        rc_share j = {loop, s, K, K * t / threads, K * (t + 1) / threads, q, g, g_stride, x, out,
                      cold, 0, flags};
        share[t] = j;
    }
    for (int t = 1; t < threads; t++)
        started[t] = pthread_create(&tid[t], NULL, run_share, &share[t]) == 0;
    run_share(&share[0]);
    int status = share[0].status;
    for (int t = 1; t < threads; t++) {
        if (started[t]) {
            pthread_join(tid[t], NULL);
        } else {
            run_share(&share[t]); /* no thread to be had: run the share here */
        }
        if (share[t].status) status = share[t].status;
    }
    return status;
}

/* The entry point: K poses of readings q (K, n_q) at g (K, n_g; g_stride 0: one g for all),
 * from the states x (K, n_x) (with ``cold``: from the spec's start), overwritten with the
 * solutions. Writes, one block after the other in ``out``, dq and h (K, n_q), and with
 * jacobians H (K, n_q, n_g) and dx_dg (K, n_x, n_g); in ``flags`` (3, K) whether the forward
 * transform converged, whether both did, and the forward iterations. ``threads`` share the
 * poses. Returns 0, or -1 when out of memory. */
int rc_redundancy(const rc_spec *s, long K, const double *q, const double *g, long g_stride,
                  double *x, int cold, double *out, long *flags, int threads) {
    return run(loop_for(s), s, K, q, g, g_stride, x, cold, out, flags, threads);
}

/* the same with run-time sizes whatever the sizes (the specialised loops' test oracle) */
int rc_redundancy_generic(const rc_spec *s, long K, const double *q, const double *g,
                          long g_stride, double *x, int cold, double *out, long *flags,
                          int threads) {
    return run(poses_any, s, K, q, g, g_stride, x, cold, out, flags, threads);
}

/* The normal equations of K poses' whitened rows (an online summary, eq. 17 and 20): M_k =
 * s_k W [J_k | e_k] (n_q, n + 1) with J_k = H_k[:, free] and e_k = dq_k + J_k d (the rows
 * shifted by d to first order: a summary linearised at x + d; d NULL: 0), G = sum_k M_k' M_k
 * ((n + 1, n + 1), row-major, overwritten): J'J, J'e and e'e at once, without the rows ever
 * stored. H (K, n_q, n_g), dq (K, n_q) and ok (K, whether both transforms converged) as
 * rc_redundancy writes them, W (n_q, n_q), s (K) the per-pose scale (NULL: 1). Returns 0; 1
 * where a pose did not converge (G not written), 2 where G's diagonal is not finite (a row
 * that is not: an overflow, or a reading far outside what the model can produce); -1 when
 * out of memory. */
int rc_gram(long K, int n_q, int n_g, const double *H, const double *dq, const long *ok,
            const double *W, const int64_t *free_cols, int n, const double *s, const double *d,
            double *G) {
    const int m = n + 1;
    for (long k = 0; k < K; k++)
        if (!ok[k]) return 1;
    double *B = malloc(sizeof(double) * (size_t)n_q * m * 2);
    if (!B) return -1;
    double *M = B + (size_t)n_q * m;
    memset(G, 0, sizeof(double) * (size_t)m * m);
    for (long k = 0; k < K; k++) {
        const double *Hk = H + (size_t)k * n_q * n_g, *dk = dq + (size_t)k * n_q;
        for (int i = 0; i < n_q; i++) {
            double e = dk[i];
            for (int j = 0; j < n; j++) {
                const double h = Hk[(size_t)i * n_g + free_cols[j]];
                B[i * m + j] = h;
                if (d) e += h * d[j];
            }
            B[i * m + n] = e;
        }
        const double sk = s ? s[k] : 1.0;
        for (int i = 0; i < n_q; i++) {
            double *Mi = M + i * m;
            for (int j = 0; j < m; j++) Mi[j] = 0.0;
            for (int l = 0; l < n_q; l++) {
                const double w = sk * W[i * n_q + l];
                if (w == 0.0) continue; /* a triangular whitener: half its entries */
                const double *Bl = B + l * m;
                for (int j = 0; j < m; j++) Mi[j] += w * Bl[j];
            }
            for (int a = 0; a < m; a++) {
                const double ma = Mi[a];
                double *Ga = G + a * m;
                for (int b = a; b < m; b++) Ga[b] += ma * Mi[b];
            }
        }
    }
    int finite = 1;
    for (int a = 0; a < m; a++) {
        if (!isfinite(G[a * m + a])) finite = 0;
        for (int b = 0; b < a; b++) G[a * m + b] = G[b * m + a];
    }
    free(B);
    return finite ? 0 : 2;
}

/* One summary's estimate and covariance, solved in the preconditioned coordinates y of
 * online calibration (x = c + T y; OnlineCalibrator._dense): the quadratic f - 2 eta'u +
 * u'Lam u (u = x - g_lin) plus the prior's |A y - b|^2 is least where A y = b, with A =
 * T'Lam T + A_p and b = T'(Lam (g_lin - c) + eta) + b_p (A_p, b_p: the prior's normal
 * equations in y; NULL: no prior). A = R'R (Cholesky), x = c + T A^-1 b, F = T R^-1 (the
 * covariance is F F'), std_i = |F_i|, and the summary's terms at x: quad = (u'Lam u, u'eta)
 * for u = x - g_lin. All (n, n) matrices row-major. Returns 0; i + 1 where A's leading minor
 * of order i + 1 is not positive definite (nothing then written); -1 when out of memory. */
int rc_dense(int n, const double *Lam, const double *eta, const double *g_lin, const double *c,
             const double *T, const double *A_p, const double *b_p, double *x, double *F,
             double *std, double *quad) {
    double *w = malloc(sizeof(double) * ((size_t)3 * n * n + 3 * (size_t)n));
    if (!w) return -1;
    double *LT = w, *A = LT + n * n, *Ri = A + n * n, *u = Ri + n * n, *b = u + n, *v = b + n;
    for (int i = 0; i < n; i++) { /* LT = Lam T, u = Lam (g_lin - c) + eta */
        double *r = LT + i * n;
        for (int j = 0; j < n; j++) r[j] = 0.0;
        double acc = eta[i];
        for (int k = 0; k < n; k++) {
            const double l = Lam[i * n + k];
            const double *t = T + k * n;
            for (int j = 0; j < n; j++) r[j] += l * t[j];
            acc += l * (g_lin[k] - c[k]);
        }
        u[i] = acc;
    }
    for (int i = 0; i < n; i++) { /* A = T' LT + A_p, b = T' u + b_p (upper triangle of A) */
        double *a = A + i * n;
        for (int j = i; j < n; j++) a[j] = A_p ? A_p[i * n + j] : 0.0;
        double acc = b_p ? b_p[i] : 0.0;
        for (int k = 0; k < n; k++) {
            const double t = T[k * n + i];
            const double *r = LT + k * n;
            for (int j = i; j < n; j++) a[j] += t * r[j];
            acc += t * u[k];
        }
        b[i] = acc;
    }
    for (int j = 0; j < n; j++) { /* A = R'R, R upper, in A's upper triangle */
        double p = A[j * n + j];
        for (int k = 0; k < j; k++) p -= A[k * n + j] * A[k * n + j];
        if (!(p > 0.0)) {
            free(w);
            return j + 1;
        }
        const double r = sqrt(p);
        A[j * n + j] = r;
        for (int i = j + 1; i < n; i++) {
            double acc = A[j * n + i];
            for (int k = 0; k < j; k++) acc -= A[k * n + j] * A[k * n + i];
            A[j * n + i] = acc / r;
        }
    }
    for (int j = n - 1; j >= 0; j--) { /* Ri = R^-1 (upper): R Ri = I, column j back up */
        for (int i = j + 1; i < n; i++) Ri[i * n + j] = 0.0;
        Ri[j * n + j] = 1.0 / A[j * n + j];
        for (int i = j - 1; i >= 0; i--) {
            double acc = 0.0;
            for (int k = i + 1; k <= j; k++) acc += A[i * n + k] * Ri[k * n + j];
            Ri[i * n + j] = -acc / A[i * n + i];
        }
    }
    for (int i = 0; i < n; i++) { /* v = Ri' b */
        double acc = 0.0;
        for (int k = 0; k <= i; k++) acc += Ri[k * n + i] * b[k];
        v[i] = acc;
    }
    for (int i = 0; i < n; i++) { /* u = y = Ri v */
        double acc = 0.0;
        for (int k = i; k < n; k++) acc += Ri[i * n + k] * v[k];
        u[i] = acc;
    }
    for (int i = 0; i < n; i++) { /* x = c + T y, F = T Ri, std */
        const double *t = T + i * n;
        double acc = c[i], ss = 0.0;
        for (int k = 0; k < n; k++) acc += t[k] * u[k];
        x[i] = acc;
        for (int j = 0; j < n; j++) {
            double f = 0.0;
            for (int k = 0; k <= j; k++) f += t[k] * Ri[k * n + j];
            F[i * n + j] = f;
            ss += f * f;
        }
        std[i] = sqrt(ss);
    }
    for (int i = 0; i < n; i++) v[i] = x[i] - g_lin[i];
    double uLu = 0.0, ue = 0.0;
    for (int i = 0; i < n; i++) {
        double acc = 0.0;
        for (int k = 0; k < n; k++) acc += Lam[i * n + k] * v[k];
        uLu += v[i] * acc;
        ue += v[i] * eta[i];
    }
    quad[0] = uLu;
    quad[1] = ue;
    free(w);
    return 0;
}

/* URDF serial chains (urdf.SerialChain: points, or the tip pose, measured) -------------
 * The model blocks of a chain evaluated numerically as urdf.Kinematics does: one pass along
 * the chain for the frames, then every joint's and parameter's twist (omega, v) in W, so
 * that a measured point x moves by omega x x + v. Called through the rc_eval signature with
 * an rc_chain as user data, in = (p, q_a, g) (no q_c): which = 0 gives the CORE blocks
 * (f_c = p - q_a, f_s, A_c = I, B_a = -I, A_s), which = 1 the PARAM blocks (L_c = 0, L_s). */
enum { EL_FIXED = 0, EL_REVOLUTE = 1, EL_PRISMATIC = 2 };

typedef struct {
    int n_el, n_pts, n_a, n_g, which;
    int pose; /* measure "pose": the (one) point, then the tip frame's rotation vector */
    /* per element: type, q column, offset column, xyz columns (3), rpy columns (3); -1: none */
    const int *el_int;   /* (n_el, 9) */
    const double *el;    /* (n_el, 9): xyz0, rpy0, axis */
    const int *tool_idx; /* (n_pts, 3), -1: the constant */
    const double *tool0; /* (n_pts, 3) */
} rc_chain;

/* (cos, sin) of an element's roll, pitch and yaw into sc (6). Within one call they are the
 * same for every pose (the geometry's), so the last ones are kept per element, per thread:
 * kept only where the three angles are exactly the same. */
#define MEMO_EL 128
static _Thread_local struct {
    double rpy[3 * MEMO_EL], sc[6 * MEMO_EL];
    int set[MEMO_EL];
} memo;

static void rpy_sincos(int k, const double *rpy, double *sc) {
    if (k >= MEMO_EL) {
        for (int c = 0; c < 3; c++) sc[2 * c] = cos(rpy[c]), sc[2 * c + 1] = sin(rpy[c]);
        return;
    }
    double *kept = memo.sc + 6 * k, *key = memo.rpy + 3 * k;
    if (!memo.set[k] || key[0] != rpy[0] || key[1] != rpy[1] || key[2] != rpy[2]) {
        for (int c = 0; c < 3; c++) kept[2 * c] = cos(rpy[c]), kept[2 * c + 1] = sin(rpy[c]);
        memcpy(key, rpy, 3 * sizeof(double));
        memo.set[k] = 1;
    }
    memcpy(sc, kept, 6 * sizeof(double));
}

/* R = Rz(yaw) Ry(pitch) Rx(roll) from rpy_sincos */
static void rpy_rotation(const double *sc, double *R) {
    double cr = sc[0], sr = sc[1], cp = sc[2], sp = sc[3], cy = sc[4], sy = sc[5];
    R[0] = cy * cp, R[1] = cy * sp * sr - sy * cr, R[2] = cy * sp * cr + sy * sr;
    R[3] = sy * cp, R[4] = sy * sp * sr + cy * cr, R[5] = sy * sp * cr - cy * sr;
    R[6] = -sp, R[7] = cp * sr, R[8] = cp * cr;
}

static void mat3(const double *A, const double *B, double *C) { /* C = A B (C may not alias) */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}

static void matvec3(const double *A, const double *x, double *y) {
    for (int i = 0; i < 3; i++) y[i] = A[3 * i] * x[0] + A[3 * i + 1] * x[1] + A[3 * i + 2] * x[2];
}

static void cross3(const double *a, const double *b, double *c) {
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* Rodrigues, as urdf.axis_rotation: I + s S + (1 - c) S S */
static void axis_rotation(const double *a, double angle, double *R) {
    double S[9] = {0.0, -a[2], a[1], a[2], 0.0, -a[0], -a[1], a[0], 0.0}, SS[9];
    mat3(S, S, SS);
    double s = sin(angle), c = 1.0 - cos(angle);
    for (int i = 0; i < 9; i++) R[i] = (i % 4 == 0 ? 1.0 : 0.0) + s * S[i] + c * SS[i];
}

static void twist_to_world(const double *R_pre, const double *t_pre, const double *w,
                           const double *v, double *wW, double *vW) {
    double c[3];
    matvec3(R_pre, w, wW);
    matvec3(R_pre, v, vW);
    cross3(wW, t_pre, c);
    for (int i = 0; i < 3; i++) vW[i] -= c[i];
}

/* the rotation vector of R as scipy's Rotation.from_matrix(R).as_rotvec() computes it (the
 * quaternion from the largest of the diagonal and the trace, then 2 atan2(|v|, w)) */
static void rotvec(const double *R, double *phi) {
    double dec[4] = {R[0], R[4], R[8], R[0] + R[4] + R[8]}, q[4];
    int c = 0;
    for (int i = 1; i < 4; i++)
        if (dec[i] > dec[c]) c = i;
    if (c != 3) {
        int i = c, j = (i + 1) % 3, k = (j + 1) % 3;
        q[i] = 1.0 - dec[3] + 2.0 * R[4 * i];
        q[j] = R[3 * j + i] + R[3 * i + j];
        q[k] = R[3 * k + i] + R[3 * i + k];
        q[3] = R[3 * k + j] - R[3 * j + k];
    } else {
        q[0] = R[7] - R[5], q[1] = R[2] - R[6], q[2] = R[3] - R[1], q[3] = 1.0 + dec[3];
    }
    double norm = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    double sgn = q[3] < 0.0 ? -1.0 : 1.0;
    for (int i = 0; i < 4; i++) q[i] *= sgn / norm;
    double v = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    double angle = 2.0 * atan2(v, q[3]), a2 = angle * angle;
    double scale = angle <= 1e-3 ? 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0 : angle / sin(angle / 2.0);
    for (int i = 0; i < 3; i++) phi[i] = scale * q[i];
}

/* J_l^-1(phi) = I - S/2 + coef S S, S = [phi]x (urdf._rotvec_inverse_jacobian) */
static void rotvec_inverse_jacobian(const double *phi, double *J) {
    double t = sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]);
    double S[9] = {0.0, -phi[2], phi[1], phi[2], 0.0, -phi[0], -phi[1], phi[0], 0.0}, SS[9];
    mat3(S, S, SS);
    double coef = t < 1e-6 ? 1.0 / 12.0 : 1.0 / (t * t) - (1.0 + cos(t)) / (2.0 * t * sin(t));
    for (int i = 0; i < 9; i++) J[i] = (i % 4 == 0 ? 1.0 : 0.0) - 0.5 * S[i] + coef * SS[i];
}

void rc_chain_eval(double *out, const double *in, void *user) {
    const rc_chain *ch = (const rc_chain *)user;
    int n_a = ch->n_a, n_g = ch->n_g, params = ch->which == 1;
    int n_s = ch->pose ? 6 : 3 * ch->n_pts;
    const double *theta = in, *q_a = in + n_a, *g = in + 2 * n_a;
    /* on the stack (the kernel may run in several threads): per element R_pre, t_pre, R_o,
     * rpy's (cos, sin), xyz; the twists of the joints (n_a, 3) and parameters (n_g, 3); the
     * points */
    double work[30 * ch->n_el + 6 * (n_a + n_g) + n_s];
    double *frames = work, *w_q = work + 30 * ch->n_el, *v_q = w_q + 3 * n_a;
    double *w_g = v_q + 3 * n_a, *v_g = w_g + 3 * n_g, *pts = v_g + 3 * n_g;
    double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, t[3] = {0, 0, 0}, T[9], dt[3];
    for (int k = 0; k < ch->n_el; k++) {
        const int *ei = ch->el_int + 9 * k;
        const double *e = ch->el + 9 * k;
        double *f = frames + 30 * k, *R_o = f + 12, *sc = f + 21, *xyz = f + 27, rpy[3];
        for (int c = 0; c < 3; c++) {
            xyz[c] = ei[3 + c] < 0 ? e[c] : g[ei[3 + c]];
            rpy[c] = ei[6 + c] < 0 ? e[3 + c] : g[ei[6 + c]];
        }
        rpy_sincos(k, rpy, sc);
        rpy_rotation(sc, R_o);
        memcpy(f, R, sizeof R);
        memcpy(f + 9, t, sizeof t);
        matvec3(R, xyz, dt);
        for (int c = 0; c < 3; c++) t[c] += dt[c];
        mat3(R, R_o, T);
        memcpy(R, T, sizeof R);
        if (ei[0] == EL_FIXED) continue;
        double q = theta[ei[1]] + (ei[2] < 0 ? 0.0 : g[ei[2]]);
        if (ei[0] == EL_REVOLUTE) {
            double Ra[9];
            axis_rotation(e + 6, q, Ra);
            mat3(R, Ra, T);
            memcpy(R, T, sizeof R);
        } else {
            double shift[3] = {q * e[6], q * e[7], q * e[8]};
            matvec3(R, shift, dt);
            for (int c = 0; c < 3; c++) t[c] += dt[c];
        }
    }
    /* the measured points */
    int n_pts = ch->n_pts;
    for (int j = 0; j < n_pts; j++) {
        double tool[3];
        for (int c = 0; c < 3; c++) {
            int idx = ch->tool_idx[3 * j + c];
            tool[c] = idx < 0 ? ch->tool0[3 * j + c] : g[idx];
        }
        matvec3(R, tool, pts + 3 * j);
        for (int c = 0; c < 3; c++) pts[3 * j + c] += t[c];
    }
    /* the twists of the joints (and parameters) in W */
    memset(w_q, 0, sizeof(double) * 6 * (n_a + n_g));
    for (int k = 0; k < ch->n_el; k++) {
        const int *ei = ch->el_int + 9 * k;
        const double *e = ch->el + 9 * k;
        const double *f = frames + 30 * k, *R_pre = f, *t_pre = f + 9, *R_o = f + 12;
        const double *sc = f + 21, *xyz = f + 27;
        if (ei[0] != EL_FIXED) {
            double axis[3], w[3] = {0, 0, 0}, v[3];
            matvec3(R_o, e + 6, axis);
            if (ei[0] == EL_REVOLUTE) {
                memcpy(w, axis, sizeof w);
                cross3(axis, xyz, v);
                for (int c = 0; c < 3; c++) v[c] = -v[c];
            } else {
                memcpy(v, axis, sizeof v);
            }
            twist_to_world(R_pre, t_pre, w, v, w_q + 3 * ei[1], v_q + 3 * ei[1]);
            if (params && ei[2] >= 0)
                twist_to_world(R_pre, t_pre, w, v, w_g + 3 * ei[2], v_g + 3 * ei[2]);
        }
        if (!params) continue;
        for (int c = 0; c < 3; c++)
            if (ei[3 + c] >= 0) {
                double zero[3] = {0, 0, 0}, unit[3] = {0, 0, 0};
                unit[c] = 1.0;
                twist_to_world(R_pre, t_pre, zero, unit, w_g + 3 * ei[3 + c], v_g + 3 * ei[3 + c]);
            }
        if (ei[6] >= 0) {
            /* dR_o/dyaw = [e_z]x R_o, dR_o/dpitch = [Rz e_y]x R_o, dR_o/droll = [Rz Ry e_x]x R_o */
            double cp = sc[2], sp = sc[3], cy = sc[4], sy = sc[5];
            double ws[3][3] = {{cy * cp, sy * cp, -sp}, {-sy, cy, 0.0}, {0.0, 0.0, 1.0}};
            for (int c = 0; c < 3; c++) {
                double v[3];
                cross3(ws[c], xyz, v);
                for (int i = 0; i < 3; i++) v[i] = -v[i];
                twist_to_world(R_pre, t_pre, ws[c], v, w_g + 3 * ei[6 + c], v_g + 3 * ei[6 + c]);
            }
        }
    }
    double Jinv[9];
    if (ch->pose) {
        rotvec(R, pts + 3);
        rotvec_inverse_jacobian(pts + 3, Jinv);
    }
    /* the blocks */
    if (!params) {
        double *f_c = out, *f_s = out + n_a, *A_c = f_s + n_s, *B_a = A_c + n_a * n_a;
        double *A_s = B_a + n_a * n_a;
        for (int i = 0; i < n_a; i++) f_c[i] = theta[i] - q_a[i];
        memcpy(f_s, pts, sizeof(double) * n_s);
        memset(A_c, 0, sizeof(double) * 2 * n_a * n_a);
        for (int i = 0; i < n_a; i++) A_c[i * n_a + i] = 1.0, B_a[i * n_a + i] = -1.0;
        for (int j = 0; j < n_pts; j++)
            for (int i = 0; i < n_a; i++) {
                double c[3];
                cross3(w_q + 3 * i, pts + 3 * j, c);
                for (int r = 0; r < 3; r++) A_s[(3 * j + r) * n_a + i] = c[r] + v_q[3 * i + r];
            }
        if (ch->pose)  /* d phi = J_l^-1 d omega */
            for (int i = 0; i < n_a; i++) {
                matvec3(Jinv, w_q + 3 * i, dt);
                for (int r = 0; r < 3; r++) A_s[(3 + r) * n_a + i] = dt[r];
            }
        return;
    }
    double *L_c = out, *L_s = out + (size_t)n_a * n_g;
    memset(L_c, 0, sizeof(double) * n_a * n_g);
    for (int j = 0; j < n_pts; j++) {
        for (int i = 0; i < n_g; i++) {
            double c[3];
            cross3(w_g + 3 * i, pts + 3 * j, c);
            for (int r = 0; r < 3; r++) L_s[(3 * j + r) * n_g + i] = c[r] + v_g[3 * i + r];
        }
        for (int b = 0; b < 3; b++) {
            int idx = ch->tool_idx[3 * j + b];
            if (idx >= 0)
                for (int r = 0; r < 3; r++) L_s[(3 * j + r) * n_g + idx] = R[3 * r + b];
        }
    }
    if (ch->pose)
        for (int i = 0; i < n_g; i++) {
            matvec3(Jinv, w_g + 3 * i, dt);
            for (int r = 0; r < 3; r++) L_s[(3 + r) * n_g + i] = dt[r];
        }
}

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernel", "The compiled per-pose kernel (loaded by ctypes).", -1,
    NULL, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }

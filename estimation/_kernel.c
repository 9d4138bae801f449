/* The per-pose loop of eq. 11-20 compiled: forward transform (Newton, eq. 12-13), its
 * sensitivity L^+ (eq. 14) from the last step's factorisation, the inverse transform with a
 * finite M_c (eq. 4-6), the inverse Jacobians (eq. 9) and H = A^- L^+ + L^- (eq. 20).
 *
 * The same algorithm as redcal.estimation.transforms and redundancy, pose by pose, with run-
 * time sizes: the same start (given), the same Gauss-Newton step (constraints eliminated by
 * the LU inverse of C_d, the rest by Householder QR), the same stopping rule and failure
 * masks. The model blocks come from C function pointers with the signature
 * void f(double *out, const double *in, void *user) (symengine's LLVM Lambdify), in =
 * (p, q_a, q_c, g), out = the blocks flattened row-major in the order of mechanism.CORE and
 * mechanism.PARAM.
 *
 * Matrices are row-major; every inner loop runs over contiguous columns. Loaded by ctypes;
 * the Python module object only lets setuptools build and install the shared library. */
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define RCOND 1e-13  /* transforms.factor's rank threshold */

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
    const double *E_r;  /* (m_r, n_k) and of the residuals; n_k = n_fc + n_s */
    /* transforms.start's default start for a cold call: 1 the first-order map
     * (p, q_c) = x_0 + M (q_a - q_a0), 2 the constant x_0 = (p0, q_c0) */
    int start;
    const double *st_qa0, *st_x0, *st_M;  /* (n_a), (n_p + n_c), (n_p + n_c, n_a) */
} rc_spec;

/* dense helpers ---------------------------------------------------------------------- */
static int all_finite(const double *a, int n) {
    for (int i = 0; i < n; i++)
        if (!isfinite(a[i])) return 0;
    return 1;
}

/* C (m, n) = A (m, l) B (l, n), or C += A B with acc */
static void mul(int m, int l, int n, const double *A, int lda, const double *B, int ldb,
                double *C, int ldc, int acc) {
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
static int lu_factor(int n, const double *A, int lda, double *lu, int *piv) {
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
static void lu_solve(int n, const double *lu, const int *piv, const double *B, int ldb, int k,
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
static int qr(int m, int n, double *A, double *tau, double rcond, double *d) {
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
static void qr_solve(int m, int n, const double *A, const double *tau, double *Y, int k,
                     double *X, double *d) {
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

/* the factorisation of min ||r + J dx|| s.t. c + C dx = 0 (transforms.Factor) -------------- */
typedef struct {
    int m_c, m_r, n, n_i, ok;
    double *LU, *B, *J_d, *A, *tau;  /* C_d's LU; A: the reduced Jacobian's QR */
    double *lu, *t1;  /* scratch */
    int *piv;
} rc_factor;

static int factor(rc_factor *f, int m_c, int m_r, int n, const double *C, const double *J) {
    f->m_c = m_c, f->m_r = m_r, f->n = n, f->n_i = n - m_c;
    int n_i = n - m_c;
    f->ok = 0;
    if (m_c) {
        if (!all_finite(C, m_c * n)) return 0;
        if (!lu_factor(m_c, C, n, f->LU, f->piv)) return 0;
        lu_solve(m_c, f->LU, f->piv, C + m_c, n, n_i, -1.0, f->B);  /* B = -C_d^-1 C_i */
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

/* dx (n, k) for c (m_c, k), r (m_r, k); 0 (and dx = 0) where the factorisation or the
 * right-hand sides are not regular. r is overwritten. */
static int solve(rc_factor *f, const double *c, double *r, int k, double *dx) {
    int m_c = f->m_c, m_r = f->m_r, n_i = f->n_i;
    if (!f->ok || (m_c && !all_finite(c, m_c * k)) || !all_finite(r, m_r * k)) {
        memset(dx, 0, sizeof(double) * f->n * k);
        return 0;
    }
    if (m_c) {
        double *a = f->t1;
        lu_solve(m_c, f->LU, f->piv, c, k, k, -1.0, a);  /* a = -C_d^-1 c */
        if (n_i == 0) {
            memcpy(dx, a, sizeof(double) * (size_t)m_c * k);
            return 1;
        }
        mul(m_r, m_c, k, f->J_d, m_c, a, k, r, k, 1);  /* r + J_d a */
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
    int n_x, n_q, n_in, n_core, n_param, n_k;
    double *in, *core, *param, *C, *J, *c, *r, *dx, *e, *xi, *G, *Ls, *d, *rhs, *WB;
    rc_factor f, g;  /* forward's last factorisation; eq. 9 / inverse Newton's */
    double *mem;
    int *ipiv;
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
    w->n_q = n_a + n_s;
    w->n_x = n_p + n_c + (s->ml ? n_a : 0);
    w->n_in = n_p + n_a + n_c + n_g;
    w->n_core = n_fc + n_s + n_fc * (n_p + n_a + n_c) + n_s * n_p;
    w->n_param = (n_fc + n_s) * n_g;
    w->n_k = n_fc + n_s;
    /* one size that bounds every matrix dimension met */
    int m = n_fc + n_s + w->n_q + w->n_x + n_a + n_c + n_p + n_g + 1;
    size_t per_factor = 8 * (size_t)m * m + (size_t)m;
    size_t total = (size_t)w->n_in + w->n_core + w->n_param + 12 * (size_t)m * m + 2 * per_factor +
                   (size_t)m * (m + n_g) * 4;
    w->mem = malloc(sizeof(double) * total);
    w->ipiv = malloc(sizeof(int) * 2 * m);
    if (!w->mem || !w->ipiv) return 0;
    double *p = w->mem;
    w->in = take(&p, w->n_in);
    w->core = take(&p, w->n_core);
    w->param = take(&p, w->n_param);
    w->C = take(&p, (size_t)m * m);
    w->J = take(&p, (size_t)m * m);
    w->c = take(&p, (size_t)m * m);
    w->r = take(&p, (size_t)m * m);
    w->dx = take(&p, (size_t)m * (m + n_g));
    w->e = take(&p, m);
    w->xi = take(&p, m);
    w->G = take(&p, (size_t)m * m);
    w->Ls = take(&p, (size_t)m * (m + n_g));
    w->d = take(&p, (size_t)m * (m + n_g));
    w->rhs = take(&p, (size_t)m * (m + n_g));
    w->WB = take(&p, (size_t)m * m);
    factor_alloc(&w->f, &p, m, m);
    factor_alloc(&w->g, &p, m, m);
    w->f.piv = w->ipiv;
    w->g.piv = w->ipiv + m;
    return 1;
}

/* block offsets in the core output */
#define F_C(s, w) ((w)->core)
#define F_S(s, w) ((w)->core + (s)->n_fc)
#define A_C(s, w) (F_S(s, w) + (s)->n_s)
#define B_A(s, w) (A_C(s, w) + (s)->n_fc * (s)->n_p)
#define B_C(s, w) (B_A(s, w) + (s)->n_fc * (s)->n_a)
#define A_S(s, w) (B_C(s, w) + (s)->n_fc * (s)->n_c)

static void eval_core(const rc_spec *s, rc_work *w) { s->core(w->core, w->in, s->core_user); }
static void eval_param(const rc_spec *s, rc_work *w) { s->param(w->param, w->in, s->param_user); }

/* in = (p, q_a, q_c, g) from a state x of the forward form */
static void forward_input(const rc_spec *s, rc_work *w, const double *x, const double *q_a) {
    int n_p = s->n_p, n_a = s->n_a, n_c = s->n_c;
    memcpy(w->in, x, sizeof(double) * n_p);
    memcpy(w->in + n_p, s->ml ? x + n_p + n_c : q_a, sizeof(double) * n_a);
    memcpy(w->in + n_p + n_a, x + n_p, sizeof(double) * n_c);
}

/* the forward form's linearisation (transforms._forward_parts): c (m_c), C (m_c, n_x),
 * r (m_r), J (m_r, n_x); returns m_c and sets *m_r */
static int forward_linearise(const rc_spec *s, rc_work *w, const double *q, int *m_r) {
    int n_p = s->n_p, n_a = s->n_a, n_c = s->n_c, n_s = s->n_s, n_fc = s->n_fc;
    int n_x = w->n_x, n_q = w->n_q;
    const double *f_c = F_C(s, w), *f_s = F_S(s, w), *A_c = A_C(s, w), *B_a = B_A(s, w),
                 *B_c = B_C(s, w), *A_s = A_S(s, w);
    double *C = w->C, *J = w->J;
    /* C = [A_c | B_c | B_a (ml)] */
    for (int i = 0; i < n_fc; i++) {
        double *row = C + (size_t)i * n_x;
        memcpy(row, A_c + (size_t)i * n_p, sizeof(double) * n_p);
        memcpy(row + n_p, B_c + (size_t)i * n_c, sizeof(double) * n_c);
        if (s->ml) memcpy(row + n_p + n_c, B_a + (size_t)i * n_a, sizeof(double) * n_a);
    }
    if (s->ml) {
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
        *m_r = n_q;
        return n_fc;
    }
    /* paper: r_s = W_s (f_s - q_s), J_s = [W_s A_s | 0] below W_c's rows when M_c is finite */
    int off = s->finite_mc ? n_fc : 0;
    double *ev = w->e;
    for (int i = 0; i < n_s; i++) ev[i] = f_s[i] - q[n_a + i];
    mul(n_s, n_s, 1, s->W_s, n_s, ev, 1, w->r + off, 1, 0);
    for (int i = 0; i < n_s; i++) memset(J + (size_t)(off + i) * n_x + n_p, 0, sizeof(double) * n_c);
    mul(n_s, n_s, n_p, s->W_s, n_s, A_s, n_p, J + (size_t)off * n_x, n_x, 0);
    *m_r = off + n_s;
    if (!s->finite_mc) {
        memcpy(w->c, f_c, sizeof(double) * n_fc);
        return n_fc;
    }
    mul(n_fc, n_fc, 1, s->W_c, n_fc, f_c, 1, w->r, 1, 0);
    mul(n_fc, n_fc, n_x, s->W_c, n_fc, C, n_x, J, n_x, 0);
    return 0;
}

/* the inverse transform's linearisation at (p, q_a, q_c) in w->in: r = W_c f_c,
 * J = W_c [B_a | B_c] */
static void inverse_linearise(const rc_spec *s, rc_work *w) {
    int n_a = s->n_a, n_c = s->n_c, n_fc = s->n_fc, n = n_a + n_c;
    for (int i = 0; i < n_fc; i++) {
        memcpy(w->WB + (size_t)i * n, B_A(s, w) + (size_t)i * n_a, sizeof(double) * n_a);
        memcpy(w->WB + (size_t)i * n + n_a, B_C(s, w) + (size_t)i * n_c, sizeof(double) * n_c);
    }
    mul(n_fc, n_fc, 1, s->W_c, n_fc, F_C(s, w), 1, w->r, 1, 0);
    mul(n_fc, n_fc, n, s->W_c, n_fc, w->WB, n, w->J, n, 0);
}

/* Gauss-Newton (transforms._newton) on one pose; x (n) updated in place. ``lin`` fills
 * w->c, C, r, J at x and returns m_c. Leaves the last factorisation in *f and the blocks of
 * the last linearisation in w->core. Returns converged; *iters the iterations. */
typedef int (*rc_lin)(const rc_spec *s, rc_work *w, double *x, const double *q, int *m_r);

static int newton(const rc_spec *s, rc_work *w, rc_factor *f, rc_lin lin, double *x, int n,
                  const double *q, int *iters) {
    double previous = 0.0;
    int done = 0, it;
    for (it = 0; it < s->max_iter; it++) {
        int m_r;
        int m_c = lin(s, w, x, q, &m_r);
        factor(f, m_c, m_r, n, w->C, w->J);
        int ok = solve(f, w->c, w->r, 1, w->dx);
        if (ok && !all_finite(w->dx, n)) ok = 0, memset(w->dx, 0, sizeof(double) * n);
        double step = 0.0;  /* NaN wins, as in numpy's max */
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

static int lin_forward(const rc_spec *s, rc_work *w, double *x, const double *q, int *m_r) {
    forward_input(s, w, x, q);
    eval_core(s, w);
    return forward_linearise(s, w, q, m_r);
}

static int lin_inverse(const rc_spec *s, rc_work *w, double *x, const double *q, int *m_r) {
    (void)q;
    memcpy(w->in + s->n_p, x, sizeof(double) * (s->n_a + s->n_c));
    eval_core(s, w);
    inverse_linearise(s, w);
    *m_r = s->n_fc;
    return 0;
}

/* A_c^- (n_a, n_p) and L_c^- (n_a, n_g) into d[:n_a] (n_a + n_c, n_p + n_g) from the blocks
 * in w->core, w->param (transforms.inverse_jacobians; W_c applied where M_c is finite) */
static int inverse_jacobians(const rc_spec *s, rc_work *w) {
    int n_p = s->n_p, n_a = s->n_a, n_c = s->n_c, n_fc = s->n_fc, n_g = s->n_g;
    int n = n_a + n_c, k = n_p + n_g;
    double *WB = w->WB, *rhs = w->rhs;
    for (int i = 0; i < n_fc; i++) {
        memcpy(WB + (size_t)i * n, B_A(s, w) + (size_t)i * n_a, sizeof(double) * n_a);
        memcpy(WB + (size_t)i * n + n_a, B_C(s, w) + (size_t)i * n_c, sizeof(double) * n_c);
        double *row = rhs + (size_t)i * k;
        const double *ac = A_C(s, w) + (size_t)i * n_p, *lc = w->param + (size_t)i * n_g;
        for (int j = 0; j < n_p; j++) row[j] = -ac[j];
        for (int j = 0; j < n_g; j++) row[n_p + j] = -lc[j];
    }
    if (s->finite_mc) {
        mul(n_fc, n_fc, n, s->W_c, n_fc, WB, n, w->J, n, 0);
        mul(n_fc, n_fc, k, s->W_c, n_fc, rhs, k, w->Ls, k, 0);
        WB = w->J, rhs = w->Ls;
    }
    rc_factor *g = &w->g;
    if (n_fc == n) {
        /* square: the LU inverse times the right-hand side (transforms._solve) */
        if (!all_finite(WB, n * n) || !lu_factor(n, WB, n, g->LU, g->piv)) return 0;
        lu_solve(n, g->LU, g->piv, rhs, k, k, 1.0, w->d);
        return all_finite(w->d, n * k);
    }
    /* least squares (transforms.lstsq): min ||WB d - rhs|| = solve(r = -rhs) */
    for (int i = 0; i < n_fc * k; i++) rhs[i] = -rhs[i];
    if (!factor(g, 0, n_fc, n, NULL, WB)) return 0;
    return solve(g, NULL, rhs, k, w->d);
}

/* one pose of redundancy.redundancy; returns converged, sets *fwd_ok and *iters */
static int pose(const rc_spec *s, rc_work *w, const double *q, const double *g, double *x,
                double *dq, double *h, double *H, double *dx_dg, int *fwd_ok, int *iters) {
    int n_p = s->n_p, n_a = s->n_a, n_c = s->n_c, n_s = s->n_s, n_fc = s->n_fc, n_g = s->n_g;
    int n_x = w->n_x, n_q = w->n_q, n_k = w->n_k;
    memcpy(w->in + n_p + n_a + n_c, g, sizeof(double) * n_g);
    int conv = newton(s, w, &w->f, lin_forward, x, n_x, q, iters);
    /* the blocks at the solution */
    forward_input(s, w, x, q);
    eval_core(s, w);
    if (s->jacobians) {
        eval_param(s, w);
        /* eq. 14: dx/dg = solve(E_c, E_r) [L_c; L_s] with the last step's factorisation */
        int m_r = w->f.m_r;
        memcpy(w->rhs, s->E_r, sizeof(double) * m_r * n_k);
        int ok = solve(&w->f, s->E_c, w->rhs, n_k, w->G);
        mul(n_x, n_k, n_g, w->G, n_k, w->param, n_g, dx_dg, n_g, 0);
        conv &= ok;
    }
    *fwd_ok = conv;
    const double *qa_h = s->ml ? x + n_p + n_c : q;
    if (!s->finite_mc) {
        double scale = 0.0;
        for (int i = 0; i < n_x; i++)
            if (fabs(x[i]) > scale) scale = fabs(x[i]);
        scale = 1e-8 * (1.0 + scale);
        const double *f_c = F_C(s, w);
        for (int i = 0; i < n_fc; i++)
            if (!(fabs(f_c[i]) <= scale)) conv = 0;
        if (s->jacobians && !inverse_jacobians(s, w)) conv = 0;
    } else {
        /* the inverse transform from the fitted (q_a', q_c) (redundancy: M_c given) */
        double *xi = w->xi;
        memcpy(xi, qa_h, sizeof(double) * n_a);
        memcpy(xi + n_a, x + n_p, sizeof(double) * n_c);
        int it_inv;
        memcpy(w->in, x, sizeof(double) * n_p);
        int ok = newton(s, w, &w->g, lin_inverse, xi, n_a + n_c, q, &it_inv);
        if (s->jacobians) {
            /* blocks of the last linearisation, L_c and L_s at the solution */
            memcpy(w->in + n_p, xi, sizeof(double) * (n_a + n_c));
            eval_param(s, w);
            ok &= inverse_jacobians(s, w);
        }
        conv &= ok;
        qa_h = xi;
    }
    /* eq. 15-16 */
    const double *f_s = F_S(s, w);
    for (int i = 0; i < n_a; i++) h[i] = qa_h[i];
    for (int i = 0; i < n_s; i++) h[n_a + i] = f_s[i];
    for (int i = 0; i < n_q; i++) dq[i] = h[i] - q[i];
    if (!s->jacobians) return conv;
    /* eq. 20: H = [A_c^-; A_s] L^+ + [L_c^-; L_s] */
    int k = n_p + n_g;
    for (int i = 0; i < n_a; i++) {
        double *row = H + (size_t)i * n_g;
        memcpy(row, w->d + (size_t)i * k + n_p, sizeof(double) * n_g);
        mul(1, n_p, n_g, w->d + (size_t)i * k, k, dx_dg, n_g, row, n_g, 1);
    }
    memcpy(H + (size_t)n_a * n_g, w->param + (size_t)n_fc * n_g, sizeof(double) * n_s * n_g);
    mul(n_s, n_p, n_g, A_S(s, w), n_p, dx_dg, n_g, H + (size_t)n_a * n_g, n_g, 1);
    if (!all_finite(H, n_q * n_g)) conv = 0;
    return conv;
}

/* the default start of a cold call (transforms.start), and q_a' = q_a for the ml form */
static void cold_start(const rc_spec *s, const double *q, double *x) {
    int n = s->n_p + s->n_c, n_a = s->n_a;
    memcpy(x, s->st_x0, sizeof(double) * n);
    if (s->start == 1)
        for (int i = 0; i < n; i++) {
            const double *M = s->st_M + (size_t)i * n_a;
            double acc = 0.0;
            for (int j = 0; j < n_a; j++) acc += (q[j] - s->st_qa0[j]) * M[j];
            x[i] += acc;
        }
    if (s->ml) memcpy(x + n, q, sizeof(double) * n_a);
}

/* The entry point: K poses of readings q (K, n_q) at g (K, n_g; g_stride 0: one g for all),
 * from the states x (K, n_x) (with ``cold``: from the spec's start), overwritten with the
 * solutions. Writes, one block after the other in ``out``, dq and h (K, n_q), and with
 * jacobians H (K, n_q, n_g) and dx_dg (K, n_x, n_g); in ``flags`` (3, K) whether the forward
 * transform converged, whether both did, and the forward iterations. Returns 0, or -1 when
 * out of memory. */
int rc_redundancy(const rc_spec *s, long K, const double *q, const double *g, long g_stride,
                  double *x, int cold, double *out, long *flags) {
    rc_work w = {0};
    if (!work_alloc(&w, s)) {
        free(w.mem), free(w.ipiv);
        return -1;
    }
    int n_q = w.n_q, n_x = w.n_x, n_g = s->n_g;
    double *dq = out, *h = dq + K * n_q, *H = h + K * n_q, *dx_dg = H + K * n_q * n_g;
    for (long k = 0; k < K; k++) {
        int f_ok, it;
        if (cold) cold_start(s, q + k * n_q, x + k * n_x);
        flags[K + k] = pose(
            s, &w, q + k * n_q, g + k * g_stride, x + k * n_x, dq + k * n_q, h + k * n_q,
            s->jacobians ? H + k * n_q * n_g : NULL, s->jacobians ? dx_dg + k * n_x * n_g : NULL,
            &f_ok, &it);
        flags[k] = f_ok;
        flags[2 * K + k] = it;
    }
    free(w.mem);
    free(w.ipiv);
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

static void rpy_matrix(const double *rpy, double *R) {
    double cr = cos(rpy[0]), sr = sin(rpy[0]), cp = cos(rpy[1]), sp = sin(rpy[1]);
    double cy = cos(rpy[2]), sy = sin(rpy[2]);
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
     * rpy, xyz; the twists of the joints (n_a, 3) and parameters (n_g, 3); the points */
    double work[27 * ch->n_el + 6 * (n_a + n_g) + n_s];
    double *frames = work, *w_q = work + 27 * ch->n_el, *v_q = w_q + 3 * n_a;
    double *w_g = v_q + 3 * n_a, *v_g = w_g + 3 * n_g, *pts = v_g + 3 * n_g;
    double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, t[3] = {0, 0, 0}, T[9], dt[3];
    for (int k = 0; k < ch->n_el; k++) {
        const int *ei = ch->el_int + 9 * k;
        const double *e = ch->el + 9 * k;
        double *f = frames + 27 * k, *R_o = f + 12, *rpy = f + 21, *xyz = f + 24;
        for (int c = 0; c < 3; c++) {
            xyz[c] = ei[3 + c] < 0 ? e[c] : g[ei[3 + c]];
            rpy[c] = ei[6 + c] < 0 ? e[3 + c] : g[ei[6 + c]];
        }
        rpy_matrix(rpy, R_o);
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
        const double *f = frames + 27 * k, *R_pre = f, *t_pre = f + 9, *R_o = f + 12;
        const double *rpy = f + 21, *xyz = f + 24;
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
            double a[3] = {0.0, 0.0, rpy[2]}, b[3] = {0.0, rpy[1], rpy[2]}, Rz[9], Rzy[9];
            rpy_matrix(a, Rz);
            rpy_matrix(b, Rzy);
            double ws[3][3] = {{Rzy[0], Rzy[3], Rzy[6]}, {Rz[1], Rz[4], Rz[7]}, {0.0, 0.0, 1.0}};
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

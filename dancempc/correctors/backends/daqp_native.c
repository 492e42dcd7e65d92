/*
 * dancempc's DAQP shim: one warm-started DAQP workspace driven through DAQP's own C API, with
 * the same calls, in the same order, as daqp.Model (daqp.pyx) makes for setup / soft_weights /
 * settings / update / solve -- without the per-call Python argument handling.
 *
 * Compiled together with DAQP's released C sources (see daqp_native.py); the problem's arrays
 * (H, A, the cost f, the bounds, sense) are the caller's (NumPy) buffers and must outlive the
 * handle. Nothing here allocates per solve.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "api.h"
#include "constants.h"
#include "types.h"

/*
 * The QP moved to its unconstrained minimum (DaqpBackend, solver.daqp_shift): x = y + xu with
 * xu = -H^-1 f, so DAQP solves min 1/2 y'Hy s.t. b - A xu (set up without f: no v = R^-T f and
 * no M v, O(m n) each, at every update). A xu = Av s with s = S xu, S the inputs' running sum
 * (s_k = the sum of the stages' inputs up to k, nu inputs a stage) and Av = A S^-1 sparse (a
 * row sees the velocities of one or two stages): O(n^2) for H^-1 f, O(m + n) for the rest.
 */
typedef struct {
    int n, m, nu;
    const double *Hinv;                /* n x n, row-major */
    const double *f, *bu, *bl;         /* the form's q and bounds (read) */
    const int *rowptr, *col;           /* Av, CSR */
    const double *val;
    double *xu, *s;                    /* n each */
    double *bu_s, *bl_s;               /* m each: the bounds DAQP reads */
} dmpc_shift;

static void dmpc_shift_apply(const dmpc_shift *sh) {
    int i, j, k, n = sh->n, nu = sh->nu;
    for (i = 0; i < n; ++i) {
        const double *row = sh->Hinv + (size_t)i * (size_t)n;
        double sum = 0.0;
        for (j = 0; j < n; ++j) sum += row[j] * sh->f[j];
        sh->xu[i] = -sum;
    }
    for (i = 0; i < nu && i < n; ++i) sh->s[i] = sh->xu[i];
    for (; i < n; ++i) sh->s[i] = sh->s[i - nu] + sh->xu[i];
    for (i = 0; i < sh->m; ++i) {
        double t = 0.0;
        for (k = sh->rowptr[i]; k < sh->rowptr[i + 1]; ++k) t += sh->val[k] * sh->s[sh->col[k]];
        /* an infinite bound (DAQP's 1e30) stays infinite */
        sh->bu_s[i] = sh->bu[i] >= DAQP_INF ? sh->bu[i] : sh->bu[i] - t;
        sh->bl_s[i] = sh->bl[i] <= -DAQP_INF ? sh->bl[i] : sh->bl[i] - t;
    }
}

int dmpc_shift_size(void) { return (int)sizeof(dmpc_shift); }

typedef struct {
    DAQPWorkspace work;
    DAQPProblem qp;
    const dmpc_shift *shift; /* or NULL: the QP as it is */
    int *sense;        /* the caller's sense flags (setup copies them into the workspace) */
    int *sense_copy;   /* setup's own copy, as daqp.Model keeps one */
    int has_solved;
    /* where dmpc_daqp_run writes (dmpc_daqp_bind): the caller's buffers */
    double *x, *lam, *info;
    int *iter;
} dmpc_daqp;

/* Set up (or set up again) the handle: daqp.Model.setup, .soft_weights and .settings. */
static int dmpc_setup(dmpc_daqp *h, double *rho, double *w, int iter_limit) {
    double setup_time = 0.0;
    int flag;
    memcpy(h->sense_copy, h->sense, sizeof(int) * (size_t)h->qp.m);
    h->qp.sense = h->sense_copy;
    allocate_daqp_settings(&h->work);
    flag = setup_daqp_main(&h->qp, &h->work, &setup_time, 0);
    if (flag < 0) return flag;
    if (!daqp_set_soft_weights(&h->work, rho, rho, w, w)) return -100;
    h->work.settings->iter_limit = iter_limit;
    h->has_solved = 0;
    return flag;
}

void dmpc_daqp_free(void *handle) {
    dmpc_daqp *h = (dmpc_daqp *)handle;
    if (h == NULL) return;
    free_daqp_workspace(&h->work);
    free_daqp_ldp(&h->work);
    free(h->sense_copy);
    free(h);
}

/*
 * A handle for the problem min 1/2 x'Hx + f'x, blower <= A x <= bupper (no simple bounds),
 * soft rows (sense & 8) weighted rho (reciprocal quadratic) and w (linear), both bounds.
 * flag_out: setup_daqp's exit flag (< 0: failed, NULL returned).
 */
void *dmpc_daqp_new(int n, int m, double *H, double *f, double *A, double *bupper,
                    double *blower, int *sense, double *rho, double *w, int iter_limit,
                    const void *shift, int *flag_out) {
    dmpc_daqp *h = (dmpc_daqp *)calloc(1, sizeof(dmpc_daqp));
    int flag;
    if (h == NULL) {
        *flag_out = -101;
        return NULL;
    }
    h->sense_copy = (int *)malloc(sizeof(int) * (size_t)(m > 0 ? m : 1));
    if (h->sense_copy == NULL) {
        free(h);
        *flag_out = -101;
        return NULL;
    }
    h->sense = sense;
    h->shift = (const dmpc_shift *)shift;
    h->qp.n = n;
    h->qp.m = m;
    h->qp.ms = 0;
    h->qp.H = H;
    h->qp.f = f;
    h->qp.A = A;
    h->qp.bupper = bupper;
    h->qp.blower = blower;
    if (h->shift != NULL) { /* DAQP sees the shifted QP: no f, the shifted bounds */
        dmpc_shift_apply(h->shift);
        h->qp.f = NULL;
        h->qp.bupper = h->shift->bu_s;
        h->qp.blower = h->shift->bl_s;
    }
    h->qp.break_points = NULL;
    h->qp.nh = 0;
    h->qp.problem_type = 0;
    flag = dmpc_setup(h, rho, w, iter_limit);
    *flag_out = flag;
    if (flag < 0) {
        dmpc_daqp_free(h);
        return NULL;
    }
    return h;
}

/*
 * daqp.Model.update(f=, bupper=, blower= [, A=]) then .solve(): the LDP's v and d (and M if
 * update_A) formed again from the caller's buffers, then DAQP's warm-started solve into x, lam.
 * info_out: [fval, solve_time_s]; iter_out: iterations. Returns DAQP's exit flag; if the
 * update itself fails (e.g. a lower bound above its upper bound), its flag, without a solve.
 */
int dmpc_daqp_solve(void *handle, int update_A, double *x, double *lam, double *info_out,
                    int *iter_out) {
    dmpc_daqp *h = (dmpc_daqp *)handle;
    DAQPResult res;
    int mask = DAQP_UPDATE_v | DAQP_UPDATE_d;
    int flag, i;
    if (h->shift != NULL) {
        if (update_A) return -102; /* the shift's Av is A's: a constant A only */
        dmpc_shift_apply(h->shift);
        mask = DAQP_UPDATE_d;
    }
    if (update_A) {
        mask |= DAQP_UPDATE_M | DAQP_UPDATE_sense;
        h->qp.sense = h->has_solved ? h->work.sense : h->sense_copy;
    }
    flag = daqp_update_ldp(mask, &h->work, &h->qp);
    info_out[0] = 0.0;
    info_out[1] = 0.0;
    *iter_out = 0;
    if (flag < 0) return flag;
    memset(&res, 0, sizeof(res));
    res.x = x;
    res.lam = lam;
    daqp_solve(&res, &h->work);
    h->has_solved = 1;
    if (h->shift != NULL && res.exitflag > 0)
        for (i = 0; i < h->qp.n; ++i) x[i] += h->shift->xu[i];
    info_out[0] = res.fval;
    info_out[1] = res.solve_time;
    *iter_out = res.iter;
    return res.exitflag;
}

/*
 * The output buffers of dmpc_daqp_run, kept in the handle (a ctypes call costs ~0.25 us per
 * argument, so the per-tick call passes two): x (n), lam (m), info (2), iterations (1).
 */
void dmpc_daqp_bind(void *handle, double *x, double *lam, double *info, int *iter) {
    dmpc_daqp *h = (dmpc_daqp *)handle;
    h->x = x;
    h->lam = lam;
    h->info = info;
    h->iter = iter;
}

/* dmpc_daqp_solve into the buffers of dmpc_daqp_bind (which must have been called). */
int dmpc_daqp_run(void *handle, int update_A) {
    dmpc_daqp *h = (dmpc_daqp *)handle;
    return dmpc_daqp_solve(handle, update_A, h->x, h->lam, h->info, h->iter);
}

/*
 * A compiled CasADi function bound to its arrays (dancempc.correctors.tickmap.CCall): the
 * generated code's entry point fn(arg, res, iw, w, mem).
 */
typedef long long int dmpc_cint; /* CasADi's casadi_int */
typedef int (*dmpc_casadi_fn)(const double **arg, double **res, dmpc_cint *iw, double *w, int mem);
typedef struct {
    void *fn;
    const double **arg;
    double **res;
    dmpc_cint *iw;
    double *w;
} dmpc_casadi_call;

static int dmpc_casadi_eval(const dmpc_casadi_call *c) {
    return ((dmpc_casadi_fn)c->fn)(c->arg, c->res, c->iw, c->w, 0);
}

/*
 * One MPC tick's compiled part in one call (NativeStep): the tick map (raw -> the QP's data,
 * the parameters P; then the form's affine map if given), DAQP's update and solve (dmpc_daqp_run), and, if DAQP solved (exit flag
 * 1 or 2) to a finite x, the step tail on u0 = x[0:3] (the inputs lead x), v0 = P[3:6] (the
 * state's velocity, heading frame) and theta = raw[2] (the pose's heading), whose other inputs
 * the caller wrote. The same compiled functions on the same arrays, in the same order, as the
 * Python calls they replace: the same numbers.
 */
typedef struct {
    void **daqp;        /* where the caller keeps the dmpc_daqp handle (a reset replaces it) */
    dmpc_casadi_call map;
    dmpc_casadi_call tail;
    const double *raw;  /* the tick map's input */
    const double *P;    /* the tick map's full parameters */
    double *tail_raw;   /* the tail's input */
    int *done;          /* out: 1 if the tail was evaluated on this solve's x, -1 if the
                           tick map failed (nothing evaluated or solved), else 0 */
    /* the form's affine map after the tick map (dancempc.correctors.affine: CompiledAffine),
       or NULL: affine_fn(affine) */
    void (*affine_fn)(const void *);
    const void *affine;
} dmpc_step;

/* DAQP's exit flag, or -200 if the tick map failed (nothing solved). */
int dmpc_step_run(const dmpc_step *s) {
    dmpc_daqp *h = (dmpc_daqp *)*s->daqp;
    int flag, i, n = h->qp.n;
    *s->done = 0;
    if (dmpc_casadi_eval(&s->map) != 0) {
        *s->done = -1;
        return -200;
    }
    if (s->affine_fn != NULL) s->affine_fn(s->affine);
    flag = dmpc_daqp_run(h, 0);
    if (flag != 1 && flag != 2) return flag;
    for (i = 0; i < n; ++i)
        if (!isfinite(h->x[i])) return flag;
    memcpy(s->tail_raw, h->x, 3 * sizeof(double));
    memcpy(s->tail_raw + 3, s->P + 3, 3 * sizeof(double));
    s->tail_raw[6] = s->raw[2];
    if (dmpc_casadi_eval(&s->tail) == 0) *s->done = 1;
    return flag;
}

/*
 * dancempc's DAQP shim: one warm-started DAQP workspace driven through DAQP's own C API, with
 * the same calls, in the same order, as daqp.Model (daqp.pyx) makes for setup / soft_weights /
 * settings / update / solve -- without the per-call Python argument handling.
 *
 * Compiled together with DAQP's released C sources (see daqp_native.py); the problem's arrays
 * (H, A, the cost f, the bounds, sense) are the caller's (NumPy) buffers and must outlive the
 * handle. Nothing here allocates per solve.
 */
#include <stdlib.h>
#include <string.h>

#include "api.h"
#include "constants.h"
#include "types.h"

typedef struct {
    DAQPWorkspace work;
    DAQPProblem qp;
    int *sense;        /* the caller's sense flags (setup copies them into the workspace) */
    int *sense_copy;   /* setup's own copy, as daqp.Model keeps one */
    int has_solved;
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
                    int *flag_out) {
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
    h->qp.n = n;
    h->qp.m = m;
    h->qp.ms = 0;
    h->qp.H = H;
    h->qp.f = f;
    h->qp.A = A;
    h->qp.bupper = bupper;
    h->qp.blower = blower;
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
    int flag;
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
    info_out[0] = res.fval;
    info_out[1] = res.solve_time;
    *iter_out = res.iter;
    return res.exitflag;
}

/*
 * The QP form's affine map out = J r + c (dancempc.correctors.affine): J in CSR with each row's
 * column indices ascending. Each row is summed as CasADi's generated sparse product sums it
 * (the row's products in column order, from 0.0, then + c; an empty row too, 0.0 + c), so
 * the result is the same to the bit; compiled without contraction (-ffp-contract=off) and
 * without reassociation. Four rows are summed side by side (four independent chains of
 * additions instead of one). CasADi drops a product whose J has no nonzero at all (then its
 * result is c itself): the tick map has no affine map then (TickMap.affine is None).
 */
typedef struct {
    int nrows;
    const int *rowptr;
    const int *col;
    const double *val;
    const double *x;
    const double *c;
    double *out;
} dmpc_affine;

int dmpc_affine_layout(int i) {
    switch (i) {
        case 0: return (int)sizeof(dmpc_affine);
        case 1: return (int)sizeof(int);
        default: return -1;
    }
}

void dmpc_affine_eval(const dmpc_affine *a) {
    const int *rowptr = a->rowptr, *col = a->col;
    const double *val = a->val, *x = a->x, *c = a->c;
    double *out = a->out;
    int i = 0, n = a->nrows;
    for (; i + 4 <= n; i += 4) {
        double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0;
        int k0 = rowptr[i], e0 = rowptr[i + 1];
        int k1 = e0, e1 = rowptr[i + 2];
        int k2 = e1, e2 = rowptr[i + 3];
        int k3 = e2, e3 = rowptr[i + 4];
        while (k0 < e0 && k1 < e1 && k2 < e2 && k3 < e3) {
            a0 += val[k0] * x[col[k0]];
            a1 += val[k1] * x[col[k1]];
            a2 += val[k2] * x[col[k2]];
            a3 += val[k3] * x[col[k3]];
            ++k0, ++k1, ++k2, ++k3;
        }
        for (; k0 < e0; ++k0) a0 += val[k0] * x[col[k0]];
        for (; k1 < e1; ++k1) a1 += val[k1] * x[col[k1]];
        for (; k2 < e2; ++k2) a2 += val[k2] * x[col[k2]];
        for (; k3 < e3; ++k3) a3 += val[k3] * x[col[k3]];
        out[i] = a0 + c[i];
        out[i + 1] = a1 + c[i + 1];
        out[i + 2] = a2 + c[i + 2];
        out[i + 3] = a3 + c[i + 3];
    }
    for (; i < n; ++i) {
        double s = 0.0;
        int k;
        for (k = rowptr[i]; k < rowptr[i + 1]; ++k) s += val[k] * x[col[k]];
        out[i] = s + c[i];
    }
}

/* The SumTree's two hot loops in C: per batch element, walk the depth of the binary tree.
 * Layout (see sumtree.py): node 0 is the root, node i has children 2i+1 and 2i+2, leaf j is node
 * first_leaf + j. Compiled once per machine by learn/sumtree.py; numpy does the same when no C
 * compiler is available, and the tests hold both to the same results. */
#include <stdint.h>

void st_update(double *sum, double *mx, int64_t first_leaf, int64_t depth,
               const int64_t *leaves, const double *prio, int64_t n) {
    for (int64_t k = 0; k < n; ++k) {
        int64_t node = first_leaf + leaves[k];
        sum[node] = prio[k];
        mx[node] = prio[k];
        for (int64_t d = 0; d < depth; ++d) {
            node = (node - 1) >> 1;
            int64_t l = 2 * node + 1;
            sum[node] = sum[l] + sum[l + 1];
            mx[node] = mx[l] > mx[l + 1] ? mx[l] : mx[l + 1];
        }
    }
}

void st_find(const double *sum, int64_t first_leaf, int64_t depth, int64_t capacity,
             const double *mass, int64_t *out, int64_t n) {
    for (int64_t k = 0; k < n; ++k) {
        double u = mass[k];
        int64_t node = 0;
        for (int64_t d = 0; d < depth; ++d) {
            int64_t l = 2 * node + 1;
            if (u >= sum[l]) {
                u -= sum[l];
                node = l + 1;
            } else {
                node = l;
            }
        }
        int64_t leaf = node - first_leaf;
        out[k] = leaf < capacity ? leaf : capacity - 1;
    }
}

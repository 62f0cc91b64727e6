/* State comparison of the fuzz oracle (see fuzz_rx.c), outside the coverage-traced unit. */
#include <stddef.h>

#include "../core/tm_ctrl.h"

static int differ(const void *a, const void *b, size_t n)
{
    const unsigned char *x = a, *y = b;
    unsigned char d = 0;
    for (size_t i = 0; i < n; i++)
        d |= (unsigned char)(x[i] ^ y[i]);
    return d != 0;
}

int oracle_state_differs(const tm_ctrl *c, const tm_ctrl *d, int tx)
{
    static tm_ctrl a, b;
    a = *c;
    b = *d;
    tm_ctrl *m[2] = {&a, &b};
    for (int k = 0; k < 2; k++) {
        for (size_t i = 0; i < sizeof m[k]->rx; i++) m[k]->rx[i] = 0;
        for (size_t i = 0; i < sizeof m[k]->scratch; i++) m[k]->scratch[i] = 0;
        for (int r = 0; r < TM_REJ_COUNT; r++) m[k]->rejected[r] = 0;
        m[k]->rx_len = 0;
        if (tx) {                            /* a version NAK: the sender moved, nothing else */
            m[k]->tx = m[0]->tx;
            m[k]->tx_seq = m[0]->tx_seq;
            m[k]->tx_dropped = m[0]->tx_dropped;
            m[k]->v1_nak_sent = m[0]->v1_nak_sent;
            m[k]->v1_nak_tick = m[0]->v1_nak_tick;
        }
    }
    return differ(&a, &b, sizeof a);
}

/* A raw pseudo-terminal for the host-side programs (host firmware, simavr harness). */
#ifndef TM_PTY_H
#define TM_PTY_H
#include <stddef.h>

/* Opens a pty in raw mode: returns the non-blocking master fd and writes the slave's path into
 * path[n]; *slave is the slave fd, held open by the caller so that reads on the master do not
 * fail with EIO while no host is attached.  -1 on failure. */
int open_pty(int *slave, char *path, size_t n);
#endif

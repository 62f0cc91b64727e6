#define _XOPEN_SOURCE 700
#define _DEFAULT_SOURCE
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <termios.h>
#include <unistd.h>

#include "pty.h"

int open_pty(int *slave, char *path, size_t n)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) || unlockpt(m))
        return -1;
    snprintf(path, n, "%s", ptsname(m));
    *slave = open(path, O_RDWR | O_NOCTTY);      /* held open: no EIO while no host is attached */
    struct termios t;
    if (*slave < 0 || tcgetattr(*slave, &t))
        return -1;
    cfmakeraw(&t);
    tcsetattr(*slave, TCSANOW, &t);
    fcntl(m, F_SETFL, fcntl(m, F_GETFL) | O_NONBLOCK);
    return m;
}

// A minimal fabplace-serve client in C++17 with POSIX sockets only: nothing Python, no library.
//
//   g++ -std=c++17 -O2 -Wall -Wextra -o fabplace-client docs/examples/client.cpp
//   ./fabplace-client 127.0.0.1 8765 lab frame0001.png                 # shipped models, defaults
//   ./fabplace-client 127.0.0.1 8765 lab frame0002.png '{"set": ["loop_closure.window=40"]}'
//
// It creates or opens the map (PUT /maps/MAP, with the optional JSON settings as body), posts
// the PNG file as a frame (POST /maps/MAP/frames, Content-Type: image/png) and prints the JSON
// answer on stdout. The bearer token, if the server wants one, is read from $FABPLACE_TOKEN.
// Exit status: 0 on a 2xx answer, 1 on an HTTP error (the server's one-line reason goes to
// stderr), 2 on a usage, file or connection error.
// tests/test_service_inputs.py compiles this file and runs it against the real server.
#include <netdb.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

#include <cctype>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>

namespace {

struct Response {
    int status = 0;
    std::string body;
};

[[noreturn]] void fail(const std::string& what) {
    std::fprintf(stderr, "fabplace-client: %s\n", what.c_str());
    std::exit(2);
}

int connect_to(const std::string& host, const std::string& port) {
    addrinfo hints{};
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    addrinfo* found = nullptr;
    if (int rc = getaddrinfo(host.c_str(), port.c_str(), &hints, &found); rc != 0)
        fail("cannot resolve " + host + ": " + gai_strerror(rc));
    int fd = -1;
    for (addrinfo* a = found; a != nullptr && fd < 0; a = a->ai_next) {
        fd = socket(a->ai_family, a->ai_socktype, a->ai_protocol);
        if (fd >= 0 && connect(fd, a->ai_addr, a->ai_addrlen) != 0) {
            close(fd);
            fd = -1;
        }
    }
    freeaddrinfo(found);
    if (fd < 0) fail("cannot connect to " + host + ":" + port + ": " + std::strerror(errno));
    timeval timeout{60, 0};  // a request never hangs for ever
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &timeout, sizeof timeout);
    setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &timeout, sizeof timeout);
    return fd;
}

// Decode a "Transfer-Encoding: chunked" body (hex size line, data, CRLF; size 0 ends it).
std::string dechunk(const std::string& raw) {
    std::string out;
    std::size_t pos = 0;
    while (true) {
        std::size_t eol = raw.find("\r\n", pos);
        if (eol == std::string::npos) fail("truncated chunked answer");
        std::size_t size = std::strtoul(raw.substr(pos, eol - pos).c_str(), nullptr, 16);
        if (size == 0) return out;
        if (eol + 2 + size > raw.size()) fail("truncated chunked answer");
        out.append(raw, eol + 2, size);
        pos = eol + 2 + size + 2;
    }
}

// One HTTP/1.1 request on its own connection ("Connection: close": the answer ends at EOF).
Response request(const std::string& host, const std::string& port, const std::string& method,
                 const std::string& path, const std::string& content_type, const std::string& body) {
    std::ostringstream head;
    head << method << ' ' << path << " HTTP/1.1\r\nHost: " << host << ':' << port
         << "\r\nConnection: close\r\nContent-Length: " << body.size() << "\r\n";
    if (!content_type.empty()) head << "Content-Type: " << content_type << "\r\n";
    if (const char* token = std::getenv("FABPLACE_TOKEN"); token != nullptr && *token != '\0')
        head << "Authorization: Bearer " << token << "\r\n";
    head << "\r\n";
    const std::string message = head.str() + body;

    int fd = connect_to(host, port);
    for (std::size_t sent = 0; sent < message.size();) {
        // MSG_NOSIGNAL: a server that closes early gives an error here, not SIGPIPE
        ssize_t n = send(fd, message.data() + sent, message.size() - sent, MSG_NOSIGNAL);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) fail(std::string("send failed: ") + std::strerror(errno));
        sent += static_cast<std::size_t>(n);
    }
    std::string raw;
    char buf[65536];
    while (true) {
        ssize_t n = recv(fd, buf, sizeof buf, 0);
        if (n < 0 && errno == EINTR) continue;
        if (n < 0) fail(std::string("receive failed: ") + std::strerror(errno));
        if (n == 0) break;
        raw.append(buf, static_cast<std::size_t>(n));
    }
    close(fd);

    std::size_t end = raw.find("\r\n\r\n");
    if (raw.compare(0, 5, "HTTP/") != 0 || end == std::string::npos) fail("not an HTTP answer");
    Response r;
    r.status = std::atoi(raw.c_str() + raw.find(' ') + 1);
    std::string headers = raw.substr(0, end);
    for (char& c : headers) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
    r.body = raw.substr(end + 4);
    if (headers.find("transfer-encoding: chunked") != std::string::npos) r.body = dechunk(r.body);
    return r;
}

}  // namespace

int main(int argc, char** argv) {
    if (argc < 5 || argc > 6) {
        std::fprintf(stderr, "usage: %s HOST PORT MAP IMAGE.png [SETTINGS_JSON]\n", argv[0]);
        return 2;
    }
    const std::string host = argv[1], port = argv[2], map = argv[3];
    std::ifstream file(argv[4], std::ios::binary);
    if (!file) fail(std::string("cannot read ") + argv[4]);
    const std::string png((std::istreambuf_iterator<char>(file)), std::istreambuf_iterator<char>());

    // PUT /maps/MAP: 201 created, 200 opened (an existing map must be given the same settings)
    const std::string settings = argc == 6 ? argv[5] : "";
    Response put = request(host, port, "PUT", "/maps/" + map, settings.empty() ? "" : "application/json",
                           settings);
    if (put.status / 100 != 2) {
        std::fprintf(stderr, "PUT /maps/%s: HTTP %d %s\n", map.c_str(), put.status, put.body.c_str());
        return 1;
    }
    Response post = request(host, port, "POST", "/maps/" + map + "/frames", "image/png", png);
    if (post.status / 100 != 2) {
        std::fprintf(stderr, "POST /maps/%s/frames: HTTP %d %s\n", map.c_str(), post.status, post.body.c_str());
        return 1;
    }
    std::printf("%s\n", post.body.c_str());
    return 0;
}

// An independent ROS 2 peer for reach-ros's tests on eProsima Fast DDS 2.9
// (Debian's libfastrtps, the DDS under ROS 2's default RMW,
// rmw_fastrtps_cpp), written from the ROS 2 DDS conventions, not from
// reach-ros: topics `rt/<name>`, types `pkg::msg::dds_::Name_`, CDR with
// the encapsulation header; services on `rq/<name>Request` and
// `rr/<name>Reply` with no header in the payload, the reply naming its
// request by the RTPS related-sample-identity (rmw_fastrtps's mapping; the
// request's related identity carries the client's reply-reader GUID, as
// rmw_fastrtps sends it).
//
// It stands in for MoveIt Servo (a RELIABLE reader of the twist input), for
// the robot (writes /tf, and /tf_static TRANSIENT_LOCAL) and for an
// operator (`ros2 service call /reach/arm std_srvs/srv/Trigger`).
//
// Usage: ros_peer_fastdds -- REACH_ROS [ARGS...]: starts reach-ros as its
// child (sent SIGTERM when this process dies), then reads one command per
// line on stdin and writes one JSON event per line on stdout:
//
//   wait_matched                          -> {"event":"matched"}
//   tf STATIC PARENT CHILD x y z qx qy qz qw AGE_S
//                                         -> {"event":"tf_sent","stamp_ns":N}
//   call SERVICE                          -> {"event":"reply",...}
//   a twist received                      -> {"event":"twist",...}
//
// Build: g++ -std=c++17 ros_peer_fastdds.cpp -lfastrtps -lfastcdr

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/publisher/qos/DataWriterQos.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/subscriber/qos/DataReaderQos.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/common/SerializedPayload.h>
#include <fastdds/rtps/common/WriteParams.h>

#include <sys/prctl.h>
#include <sys/select.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <cstdio>
#include <cstring>
#include <functional>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

using namespace eprosima::fastdds::dds;
using eprosima::fastcdr::Cdr;
using eprosima::fastcdr::FastBuffer;
using eprosima::fastrtps::rtps::SerializedPayload_t;
using eprosima::fastrtps::rtps::InstanceHandle_t;

// --- The messages, in ROS field order ---------------------------------

struct Time {
    int32_t sec = 0;
    uint32_t nanosec = 0;
};

struct Header {
    Time stamp;
    std::string frame_id;
};

struct TwistStamped {
    Header header;
    double linear[3] = {0, 0, 0};
    double angular[3] = {0, 0, 0};
};

struct TransformStamped {
    Header header;
    std::string child_frame_id;
    double translation[3] = {0, 0, 0};
    double rotation_xyzw[4] = {0, 0, 0, 1};
};

struct TfMessage {
    std::vector<TransformStamped> transforms;
};

// std_srvs/Trigger: the request's one placeholder member (an IDL struct
// cannot be empty).
struct TriggerRequest {
    uint8_t structure_needs_at_least_one_member = 0;
};

struct TriggerResponse {
    bool success = false;
    std::string message;
};

void put(Cdr& c, const Header& h) {
    c << h.stamp.sec << h.stamp.nanosec << h.frame_id;
}
void get(Cdr& c, Header& h) {
    c >> h.stamp.sec >> h.stamp.nanosec >> h.frame_id;
}
void put(Cdr& c, const TwistStamped& m) {
    put(c, m.header);
    for (double v : m.linear) c << v;
    for (double v : m.angular) c << v;
}
void get(Cdr& c, TwistStamped& m) {
    get(c, m.header);
    for (double& v : m.linear) c >> v;
    for (double& v : m.angular) c >> v;
}
void put(Cdr& c, const TfMessage& m) {
    c << static_cast<uint32_t>(m.transforms.size());
    for (const auto& t : m.transforms) {
        put(c, t.header);
        c << t.child_frame_id;
        for (double v : t.translation) c << v;
        for (double v : t.rotation_xyzw) c << v;
    }
}
void get(Cdr& c, TfMessage& m) {
    uint32_t n = 0;
    c >> n;
    m.transforms.resize(n);
    for (auto& t : m.transforms) {
        get(c, t.header);
        c >> t.child_frame_id;
        for (double& v : t.translation) c >> v;
        for (double& v : t.rotation_xyzw) c >> v;
    }
}
void put(Cdr& c, const TriggerRequest& m) {
    c << m.structure_needs_at_least_one_member;
}
void get(Cdr& c, TriggerRequest& m) {
    c >> m.structure_needs_at_least_one_member;
}
void put(Cdr& c, const TriggerResponse& m) {
    c << m.success << m.message;
}
void get(Cdr& c, TriggerResponse& m) {
    c >> m.success >> m.message;
}

// A topic type: CDR (little or big endian, as the writer chose) behind the
// 4-byte encapsulation header. Bounded by `max` bytes, plenty for these
// messages' strings.
template <class T>
class CdrType : public TopicDataType {
public:
    CdrType(const char* name, uint32_t max) : max_(max) {
        setName(name);
        m_typeSize = max + 4;
        m_isGetKeyDefined = false;
    }
    bool serialize(void* data, SerializedPayload_t* payload) override {
        FastBuffer buffer(reinterpret_cast<char*>(payload->data), payload->max_size);
        Cdr c(buffer, Cdr::DEFAULT_ENDIAN, Cdr::DDS_CDR);
        payload->encapsulation = c.endianness() == Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
        try {
            c.serialize_encapsulation();
            put(c, *static_cast<T*>(data));
        } catch (...) {
            return false;
        }
        payload->length = static_cast<uint32_t>(c.getSerializedDataLength());
        return true;
    }
    bool deserialize(SerializedPayload_t* payload, void* data) override {
        FastBuffer buffer(reinterpret_cast<char*>(payload->data), payload->length);
        Cdr c(buffer, Cdr::DEFAULT_ENDIAN, Cdr::DDS_CDR);
        try {
            c.read_encapsulation();
            payload->encapsulation = c.endianness() == Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
            get(c, *static_cast<T*>(data));
        } catch (...) {
            return false;
        }
        return true;
    }
    std::function<uint32_t()> getSerializedSizeProvider(void*) override {
        uint32_t n = max_ + 4;
        return [n]() { return n; };
    }
    void* createData() override { return new T(); }
    void deleteData(void* data) override { delete static_cast<T*>(data); }
    bool getKey(void*, InstanceHandle_t*, bool) override { return false; }

private:
    uint32_t max_;
};

// --- Output --------------------------------------------------------------

std::string json_string(const std::string& s) {
    std::string out = "\"";
    for (unsigned char ch : s) {
        if (ch == '"' || ch == '\\') {
            out += '\\';
            out += static_cast<char>(ch);
        } else if (ch < 0x20) {
            char esc[8];
            std::snprintf(esc, sizeof esc, "\\u%04x", ch);
            out += esc;
        } else {
            out += static_cast<char>(ch);
        }
    }
    return out + "\"";
}

void emit(const std::string& line) {
    std::cout << line << "\n" << std::flush;
}

std::string num(double v) {
    char b[40];
    std::snprintf(b, sizeof b, "%.17g", v);
    return b;
}

int64_t realtime_ns() {
    return std::chrono::duration_cast<std::chrono::nanoseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
}

double monotonic_s() {
    return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// --- The peer ------------------------------------------------------------

struct Peer {
    DomainParticipant* dp = nullptr;
    Publisher* pub = nullptr;
    Subscriber* sub = nullptr;
    DataReader* twist_reader = nullptr;
    DataWriter* tf_writer = nullptr;
    DataWriter* tf_static_writer = nullptr;
    struct Service {
        std::string name;
        DataWriter* request = nullptr;
        DataReader* reply = nullptr;
    };
    std::vector<Service> services;
    pid_t child = -1;

    DataWriterQos writer_qos(int depth, bool transient_local) {
        DataWriterQos q = DATAWRITER_QOS_DEFAULT;
        q.reliability().kind = RELIABLE_RELIABILITY_QOS;
        q.durability().kind = transient_local ? TRANSIENT_LOCAL_DURABILITY_QOS : VOLATILE_DURABILITY_QOS;
        q.history().kind = KEEP_LAST_HISTORY_QOS;
        q.history().depth = depth;
        return q;
    }
    DataReaderQos reader_qos(int depth) {
        DataReaderQos q = DATAREADER_QOS_DEFAULT;
        q.reliability().kind = RELIABLE_RELIABILITY_QOS;
        q.durability().kind = VOLATILE_DURABILITY_QOS;
        q.history().kind = KEEP_LAST_HISTORY_QOS;
        q.history().depth = depth;
        return q;
    }
    // Registers a type with the participant, which shares its ownership.
    std::string type(TopicDataType* t) {
        TypeSupport ts(t);
        if (ts.register_type(dp) != ReturnCode_t::RETCODE_OK) throw std::runtime_error("type");
        return ts.get_type_name();
    }
    Topic* topic(const std::string& name, const std::string& type_name) {
        Topic* t = dp->create_topic(name, type_name, TOPIC_QOS_DEFAULT);
        if (t == nullptr) throw std::runtime_error("topic " + name);
        return t;
    }

    void start() {
        dp = DomainParticipantFactory::get_instance()->create_participant(0, PARTICIPANT_QOS_DEFAULT);
        if (dp == nullptr) throw std::runtime_error("participant");
        pub = dp->create_publisher(PUBLISHER_QOS_DEFAULT);
        sub = dp->create_subscriber(SUBSCRIBER_QOS_DEFAULT);
        std::string twist = type(new CdrType<TwistStamped>("geometry_msgs::msg::dds_::TwistStamped_", 512));
        std::string tf = type(new CdrType<TfMessage>("tf2_msgs::msg::dds_::TFMessage_", 4096));
        twist_reader = sub->create_datareader(topic("rt/servo_node/delta_twist_cmds", twist), reader_qos(100));
        tf_writer = pub->create_datawriter(topic("rt/tf", tf), writer_qos(100, false));
        tf_static_writer = pub->create_datawriter(topic("rt/tf_static", tf), writer_qos(1, true));
        std::string rq = type(new CdrType<TriggerRequest>("std_srvs::srv::dds_::Trigger_Request_", 16));
        std::string rr = type(new CdrType<TriggerResponse>("std_srvs::srv::dds_::Trigger_Response_", 1024));
        for (const char* name : {"arm", "disarm", "teach"}) {
            Service s;
            s.name = name;
            s.request = pub->create_datawriter(topic(std::string("rq/reach/") + name + "Request", rq),
                                               writer_qos(10, false));
            s.reply = sub->create_datareader(topic(std::string("rr/reach/") + name + "Reply", rr),
                                             reader_qos(10));
            services.push_back(s);
        }
        if (!twist_reader || !tf_writer || !tf_static_writer) throw std::runtime_error("endpoints");
    }

    bool matched() {
        SubscriptionMatchedStatus sm;
        PublicationMatchedStatus pm;
        twist_reader->get_subscription_matched_status(sm);
        if (sm.current_count == 0) return false;
        for (DataWriter* w : {tf_writer, tf_static_writer}) {
            w->get_publication_matched_status(pm);
            if (pm.current_count == 0) return false;
        }
        for (auto& s : services) {
            s.request->get_publication_matched_status(pm);
            s.reply->get_subscription_matched_status(sm);
            if (pm.current_count == 0 || sm.current_count == 0) return false;
        }
        return true;
    }

    void drain() {
        TwistStamped m;
        SampleInfo info;
        while (twist_reader->take_next_sample(&m, &info) == ReturnCode_t::RETCODE_OK) {
            if (!info.valid_data) continue;
            std::ostringstream o;
            o << "{\"event\":\"twist\",\"stamp\":[" << m.header.stamp.sec << "," << m.header.stamp.nanosec
              << "],\"frame_id\":" << json_string(m.header.frame_id) << ",\"linear\":[" << num(m.linear[0])
              << "," << num(m.linear[1]) << "," << num(m.linear[2]) << "],\"angular\":[" << num(m.angular[0])
              << "," << num(m.angular[1]) << "," << num(m.angular[2]) << "]}";
            emit(o.str());
        }
    }

    void check_child() {
        int status = 0;
        if (child > 0 && waitpid(child, &status, WNOHANG) == child) {
            emit("{\"event\":\"exited\",\"code\":" + std::to_string(WIFEXITED(status) ? WEXITSTATUS(status) : -1) +
                 "}");
            std::exit(0);
        }
    }

    // Waits for `cond`, draining twists meanwhile; a hang guard of 60 s.
    void wait(const std::function<bool()>& cond, const std::string& what) {
        double give_up = monotonic_s() + 60.0;
        while (!cond()) {
            drain();
            check_child();
            if (monotonic_s() > give_up) {
                emit("{\"event\":\"error\",\"what\":" + json_string("hang guard: " + what) + "}");
                std::exit(1);
            }
            usleep(2000);
        }
    }

    void tf(const std::vector<std::string>& w) {
        // tf STATIC PARENT CHILD x y z qx qy qz qw AGE_S
        if (w.size() != 12) {
            emit("{\"event\":\"error\",\"what\":\"tf takes 11 arguments\"}");
            return;
        }
        bool is_static = w[1] == "1";
        int64_t stamp = realtime_ns() - static_cast<int64_t>(std::stod(w[11]) * 1e9);
        TransformStamped t;
        t.header.stamp.sec = static_cast<int32_t>(stamp / 1000000000);
        t.header.stamp.nanosec = static_cast<uint32_t>(stamp % 1000000000);
        t.header.frame_id = w[2];
        t.child_frame_id = w[3];
        for (int i = 0; i < 3; ++i) t.translation[i] = std::stod(w[4 + i]);
        for (int i = 0; i < 4; ++i) t.rotation_xyzw[i] = std::stod(w[7 + i]);
        TfMessage m;
        m.transforms.push_back(t);
        (is_static ? tf_static_writer : tf_writer)->write(&m);
        emit("{\"event\":\"tf_sent\",\"stamp_ns\":" + std::to_string(stamp) + ",\"child\":" +
             json_string(t.child_frame_id) + "}");
    }

    // One service call, as rmw_fastrtps makes it: the request's related
    // sample identity names the client's reply reader (sequence number
    // unknown); the server's reply names the request (its sequence number)
    // in its own related sample identity. Discovery is not symmetric, so,
    // as a ROS client with a timeout does, the request is sent again every
    // second until one is answered.
    void call(const std::string& name) {
        Service* s = nullptr;
        for (auto& x : services)
            if (x.name == name) s = &x;
        if (s == nullptr) {
            emit("{\"event\":\"error\",\"what\":" + json_string("unknown service " + name) + "}");
            return;
        }
        std::vector<eprosima::fastrtps::rtps::SampleIdentity> sent;
        double next_send = 0.0;
        TriggerResponse answer;
        bool answered = false;
        wait(
            [&]() {
                double now = monotonic_s();
                if (now >= next_send) {
                    TriggerRequest rq;
                    eprosima::fastrtps::rtps::WriteParams params;
                    eprosima::fastrtps::rtps::SampleIdentity related;
                    related.writer_guid(s->reply->guid());
                    related.sequence_number(eprosima::fastrtps::rtps::SequenceNumber_t::unknown());
                    params.related_sample_identity(related);
                    if (s->request->write(&rq, params)) sent.push_back(params.sample_identity());
                    next_send = now + 1.0;
                }
                TriggerResponse r;
                SampleInfo info;
                while (s->reply->take_next_sample(&r, &info) == ReturnCode_t::RETCODE_OK) {
                    if (!info.valid_data) continue;
                    const auto& rel = info.related_sample_identity;
                    for (const auto& id : sent) {
                        bool guid_ok = rel.writer_guid() == id.writer_guid() ||
                                       rel.writer_guid() == s->reply->guid();
                        if (guid_ok && rel.sequence_number() == id.sequence_number()) {
                            answer = r;
                            answered = true;
                        }
                    }
                }
                return answered;
            },
            "the answer to " + name);
        emit("{\"event\":\"reply\",\"service\":" + json_string(name) +
             ",\"attempts\":" + std::to_string(sent.size()) + ",\"success\":" +
             (answer.success ? "true" : "false") + ",\"message\":" + json_string(answer.message) + "}");
    }

    void command(const std::string& line) {
        std::istringstream in(line);
        std::vector<std::string> w;
        for (std::string x; in >> x;) w.push_back(x);
        if (w.empty()) return;
        if (w[0] == "wait_matched") {
            wait([&]() { return matched(); }, "reach-ros's endpoints");
            emit("{\"event\":\"matched\"}");
        } else if (w[0] == "tf") {
            tf(w);
        } else if (w[0] == "call" && w.size() == 2) {
            call(w[1]);
        } else {
            emit("{\"event\":\"error\",\"what\":" + json_string("unknown command: " + line) + "}");
        }
    }
};

int main(int argc, char** argv) {
    int split = 1;
    while (split < argc && std::strcmp(argv[split], "--") != 0) ++split;
    if (split + 1 >= argc) {
        std::cerr << "usage: ros_peer_fastdds -- REACH_ROS [ARGS...]\n";
        return 2;
    }
    Peer peer;
    try {
        peer.start();
    } catch (const std::exception& e) {
        emit(std::string("{\"event\":\"error\",\"what\":") + json_string(e.what()) + "}");
        return 1;
    }
    pid_t child = fork();
    if (child == 0) {
        prctl(PR_SET_PDEATHSIG, SIGTERM);
        execvp(argv[split + 1], argv + split + 1);
        std::perror("exec reach-ros");
        _exit(127);
    }
    peer.child = child;
    emit("{\"event\":\"spawned\",\"pid\":" + std::to_string(child) + "}");
    std::string buffered;
    char chunk[4096];
    while (true) {
        fd_set fds;
        FD_ZERO(&fds);
        FD_SET(0, &fds);
        timeval tv{0, 2000};
        int ready = select(1, &fds, nullptr, nullptr, &tv);
        peer.drain();
        peer.check_child();
        if (ready <= 0) continue;
        ssize_t n = read(0, chunk, sizeof chunk);
        if (n <= 0) {
            kill(child, SIGTERM);
            waitpid(child, nullptr, 0);
            return 0;
        }
        buffered.append(chunk, static_cast<size_t>(n));
        for (size_t at; (at = buffered.find('\n')) != std::string::npos;) {
            std::string line = buffered.substr(0, at);
            buffered.erase(0, at + 1);
            peer.command(line);
        }
    }
}
